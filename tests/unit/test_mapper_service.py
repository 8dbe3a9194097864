"""MapperService: several maps side by side, determinism, rate limiting, region versions."""

from __future__ import annotations

import numpy as np
import pytest

from clients.sim.robot import SimRobot
from services.runtime.errors import BadRequestError, NotFoundError, RegionTooLargeError
from services.mapper.service import MapperService, MapperSettings
from services.runtime.observation import Observation


def observations(map_id: str, robot_id: str, n: int, seed: int) -> list[Observation]:
    sim = SimRobot(robot_id, "room", route=seed % 3, sensors="p3dx16", map_id=map_id, seed=seed)
    config = sim.config()
    return [Observation(k + 1, robot_id, map_id, config, sim.next_scan()) for k in range(n)]


def test_maps_coexist_and_replay_is_bit_for_bit() -> None:
    obs = observations("a", "r1", 120, 1) + observations("b", "r2", 120, 2)
    obs.sort(key=lambda o: o.scan.seq)  # interleave the two robots
    first, second = MapperService(), MapperService()
    first.apply(obs)
    for k in range(0, len(obs), 37):  # different batching, same order
        second.apply(obs[k : k + 37])
    assert first.map_ids() == ["a", "b"]
    for map_id in ("a", "b"):
        m1, m2 = first.get_map(map_id), second.get_map(map_id)
        assert m1.tiles.digest() == m2.tiles.digest()
        assert m1.summary().scans_integrated == 120 and m1.summary().robots == [f"r{1 if map_id == 'a' else 2}"]
    assert first.get_map("a").tiles.digest() != first.get_map("b").tiles.digest()
    with pytest.raises(NotFoundError):
        first.get_map("c")


def test_rate_limit_skips_readings_of_a_standing_robot() -> None:
    obs = observations("a", "r1", 1, 3)
    standing = [Observation(k + 1, "r1", "a", obs[0].config, obs[0].scan.model_copy(update={"seq": k}))
                for k in range(20)]
    limited, unlimited = MapperService(), MapperService(MapperSettings(min_move_cells=0.0, min_turn_deg=0.0))
    limited.apply(standing)
    unlimited.apply(standing)
    echoes = sum(r is not None for r in obs[0].scan.ranges_m)
    assert limited.get_map("a").readings_integrated == echoes
    assert unlimited.get_map("a").readings_integrated == 20 * echoes


def test_simplified_model_differs_from_halting() -> None:
    obs = observations("a", "r1", 60, 4)
    halting, simplified = MapperService(), MapperService(MapperSettings(model="simplified"))
    halting.apply(obs)
    simplified.apply(obs)
    assert halting.get_map("a").tiles.digest() != simplified.get_map("a").tiles.digest()
    assert simplified.get_map("a").summary().model == "simplified"


def test_region_reads_and_versions() -> None:
    service = MapperService()
    obs = observations("a", "r1", 50, 5)
    service.apply(obs[:25])
    state = service.get_map("a")
    whole, ox, oy, version = state.read_region(None, 10**8)
    assert whole.dtype == np.float32 and whole.size > 0 and version == 25
    far = (500.0, 500.0, 501.0, 501.0)
    assert state.region_version(far) == 0
    service.apply(obs[25:])
    # A tile's version is the map version of the scan that last changed it (not every scan does).
    assert 25 < state.region_version(None) <= 50 and state.region_version(far) == 0
    with pytest.raises(BadRequestError):
        state.read_region((1.0, 1.0, 0.0, 2.0), 10**8)
    with pytest.raises(RegionTooLargeError):
        state.read_region((0.0, 0.0, 1000.0, 1000.0), 10**6)


def test_pose_covariance_is_tracked_and_external_covariance_wins() -> None:
    service = MapperService(MapperSettings(model="uncertainty"))
    obs = observations("a", "r1", 40, 6)
    service.apply(obs[:20])
    tracked = service.robot_pose("r1")
    assert tracked is not None
    _, cov = tracked
    assert cov[0, 0] > 0 and np.allclose(cov, cov.T)
    service.apply(obs[20:30])
    assert service.robot_pose("r1")[1][0, 0] > cov[0, 0]  # dead reckoning only grows
    given = [1e-4, 0, 0, 0, 2e-4, 0, 0, 0, 1e-5]
    ext = Observation(31, "r1", "a", obs[30].config, obs[30].scan.model_copy(update={"pose_covariance": given}))
    service.apply([ext])
    assert np.allclose(service.robot_pose("r1")[1].ravel(), given)
    assert service.get_map("a").summary().model == "uncertainty"


def test_uncertainty_model_maps_differ_and_too_uncertain_readings_are_skipped() -> None:
    obs = observations("a", "r1", 80, 7)
    halting = MapperService(MapperSettings(model="halting"))
    uncertain = MapperService(MapperSettings(model="uncertainty"))
    halting.apply(obs)
    uncertain.apply(obs)
    assert uncertain.get_map("a").readings_integrated > 0
    assert halting.get_map("a").tiles.digest() != uncertain.get_map("a").tiles.digest()
    strict = MapperService(MapperSettings(model="uncertainty", max_position_ellipse_m=1e-6))
    strict.apply(obs)
    assert strict.integrator.readings_too_uncertain > 0


def _ir_observations(n: int) -> list[Observation]:
    from clients.sim.fusion_world import FusionRobot, default_crowd, fusion_office

    robot = FusionRobot("ir1", fusion_office(), 0, crowd=default_crowd(0), seed=1, map_id="f")
    config = robot.config()
    return [Observation(k + 1, "ir1", "f", config, robot.next_scan()) for k in range(n)]


def test_robots_with_ir_take_the_fusion_path_and_feed_the_dynamic_layer() -> None:
    obs = _ir_observations(150)
    assert any(s.kind == "ir" for s in obs[0].config.sensors)
    sonar_only = [Observation(o.jseq, o.robot_id, o.map_id,
                              o.config.model_copy(update={"sensors": o.config.sensors[:16]}),
                              o.scan.model_copy(update={"ranges_m": o.scan.ranges_m[:16]})) for o in obs]
    # The fusion modes apply to the conventional model (an uncertainty-aware map takes IR independently).
    independent, gated, plain = (MapperService(MapperSettings(resolution_m=0.05, model="halting", fusion=f,
                                                              dynamic_maps=d))
                                 for f, d in (("independent", ("f",)), ("gated", ()), ("independent", ())))
    independent.apply(obs)
    gated.apply(obs)
    plain.apply(sonar_only)
    digests = {s.get_map("f").tiles.digest() for s in (independent, gated, plain)}
    assert len(digests) == 3  # IR changes the map, and the fusion mode matters
    dyn, _, _, _ = independent.read_dynamic("f", None, 10**8)
    assert dyn.shape[0] > 0 and np.abs(dyn).max() > 0
    with pytest.raises(NotFoundError):
        gated.read_dynamic("f", None, 10**8)
    # Same inputs, same maps (the dynamic layer decays by scan stamps, not the wall clock).
    again = MapperService(MapperSettings(resolution_m=0.05, model="halting", fusion="independent",
                                         dynamic_maps=("f",)))
    again.apply(obs)
    assert again.get_map("f").tiles.digest() == independent.get_map("f").tiles.digest()
    assert np.array_equal(again.read_dynamic("f", None, 10**8)[0], dyn)


def test_an_uncertainty_map_feeds_its_dynamic_layer_too() -> None:
    """The dynamic layer does not depend on the map's model: on the default (uncertainty-aware) model the
    walking people of the IR scenario show in it, and the static map is the uncertainty model's."""
    obs = _ir_observations(150)
    with_layer = MapperService(MapperSettings(resolution_m=0.05, dynamic_maps=("f",)))
    without = MapperService(MapperSettings(resolution_m=0.05))
    with_layer.apply(obs)
    without.apply(obs)
    assert with_layer.get_map("f").model == "uncertainty"
    dyn, _, _, _ = with_layer.read_dynamic("f", None, 10**8)
    assert dyn.shape[0] > 0 and np.abs(dyn).max() > 0
    # The layer's per-scan fusion points change nothing in the static map's evidence per cell beyond rounding.
    a = with_layer.get_map("f").read_region(None, 10**8)[0]
    b = without.get_map("f").read_region(None, 10**8)[0]
    assert a.shape == b.shape and np.abs(a - b).max() < 1e-3


@pytest.mark.parametrize("model", ["uncertainty", "halting"])
def test_kernel_threads_give_the_serial_map_bit_for_bit(model: str) -> None:
    """Robots' kernel calls of a batch run side by side (MapperSettings.integrate_threads); the map, each
    robot's local grid and the counts are those of one thread."""
    obs = [o for k in range(5) for o in observations("a", f"r{k}", 60, 10 + k)]
    obs.sort(key=lambda o: (o.scan.seq, o.robot_id))  # five robots interleaved, so batches hold several
    serial = MapperService(MapperSettings(model=model, integrate_threads=1))  # type: ignore[arg-type]
    threaded = MapperService(MapperSettings(model=model, integrate_threads=2))  # type: ignore[arg-type]
    for k in range(0, len(obs), 40):
        serial.apply(obs[k : k + 40])
        threaded.apply(obs[k : k + 40])
    a, b = serial.get_map("a"), threaded.get_map("a")
    assert a.tiles.digest() == b.tiles.digest()
    assert sorted(a.locals) == sorted(b.locals) == [f"r{k}" for k in range(5)]
    for robot_id in a.locals:
        assert a.locals[robot_id].tiles.digest() == b.locals[robot_id].tiles.digest()
    assert a.readings_integrated == b.readings_integrated > 0
    assert threaded.integrator._pool is not None  # the threads did run
    threaded.stop()
    with pytest.raises(BadRequestError):
        MapperSettings(integrate_threads=0)


class _CountingPool:
    """A pool that records what is submitted to it (by function name), then runs it."""

    def __init__(self, pool: object) -> None:
        self.pool = pool
        self.names: list[str] = []

    def submit(self, fn: object, *args: object) -> object:
        self.names.append(getattr(fn, "__name__", ""))
        return self.pool.submit(fn, *args)  # type: ignore[attr-defined]


@pytest.mark.parametrize("model", ["uncertainty", "halting"])
def test_kernels_started_during_a_batch_give_the_serial_map_bit_for_bit(
    model: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A robot's kernels start on a pool thread once it has DISPATCH_PARTS scans in the batch, while the
    mapper thread takes the batch's later scans (ScanIntegrator._dispatch). Large batches of eight
    interleaved robots: tasks are started before the batch's end, and the maps, local grids and counts are
    those of one thread, bit for bit."""
    from services.mapper import integration

    obs = [o for k in range(8) for o in observations("a", f"r{k}", 48, 30 + k)]
    obs.sort(key=lambda o: (o.scan.seq, o.robot_id))
    serial = MapperService(MapperSettings(model=model, integrate_threads=1))  # type: ignore[arg-type]
    threaded = MapperService(MapperSettings(model=model, integrate_threads=2))  # type: ignore[arg-type]
    real = integration.ScanIntegrator._executor
    counting: list[_CountingPool] = []

    def executor(self: integration.ScanIntegrator) -> object:
        if not counting:
            counting.append(_CountingPool(real(self)))
        return counting[0]

    monkeypatch.setattr(integration.ScanIntegrator, "_executor", executor)
    for k in range(0, len(obs), 128):
        serial.apply(obs[k : k + 128])
        threaded.apply(obs[k : k + 128])
    # Each batch holds 16 scans of each robot: its first DISPATCH_PARTS start a task whatever the timing.
    assert counting and counting[0].names.count("_integrate_taken") >= 8 * (len(obs) // 128)
    a, b = serial.get_map("a"), threaded.get_map("a")
    assert a.tiles.digest() == b.tiles.digest()
    for robot_id in a.locals:
        assert a.locals[robot_id].tiles.digest() == b.locals[robot_id].tiles.digest()
        assert a.locals[robot_id].stats.fusions == b.locals[robot_id].stats.fusions
    assert a.readings_integrated == b.readings_integrated > 0
    threaded.stop()


def test_a_failing_task_started_during_the_batch_leaves_only_its_robot_unfused(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A robot's kernels that fail on a pool thread while the batch goes on: the other robots are fused,
    that one is not, the error reaches the caller, and no task is left running."""
    from services.mapper import integration

    obs = [o for k in range(4) for o in observations("a", f"r{k}", 8, 40 + k)]
    obs.sort(key=lambda o: (o.scan.seq, o.robot_id))
    service = MapperService(MapperSettings(model="halting", integrate_threads=2))
    real = integration.ScanIntegrator._integrate_taken

    def failing(self: integration.ScanIntegrator, state: object, grid: object, parts: list[object]) -> int:
        if getattr(grid, "robot_id", None) == "r2" and parts:
            raise RuntimeError("kernel failed")
        return real(self, state, grid, parts)  # type: ignore[arg-type]

    monkeypatch.setattr(integration.ScanIntegrator, "_integrate_taken", failing)
    with pytest.raises(RuntimeError, match="kernel failed"):
        service.apply(obs)
    fused = {rid: grid.stats.fusions for rid, grid in service.get_map("a").locals.items()}
    assert fused["r2"] == 0 and all(fused[r] > 0 for r in ("r0", "r1", "r3")), fused
    service.stop()


def test_every_registered_model_maps_and_the_command_line_offers_exactly_them() -> None:
    """schemas/models.py is the one list of sensor models: each maps walls and free space from robots that
    report exact poses (a zero pose_covariance), and the parser's --model choices are that list."""
    from schemas.models import SENSOR_MODEL_NAMES, SENSOR_MODELS
    from services.commands.cli import build_parser

    obs = observations("a", "r1", 40, 6)
    zero = {"pose_covariance": [0.0] * 9}
    exact = [Observation(o.jseq, o.robot_id, o.map_id, o.config, o.scan.model_copy(update=zero)) for o in obs]
    grids = {}
    for name in SENSOR_MODEL_NAMES:
        service = MapperService(MapperSettings(model=name))
        service.apply(exact)
        state = service.get_map("a")
        assert state.summary().model == name and state.readings_integrated > 0
        grids[name] = state.read_region((-1.0, -1.0, 7.0, 7.0), 10**6)[0]
        assert (grids[name] > 1.0).any() and (grids[name] < -1.0).any()  # walls and free space
    assert not np.allclose(grids["halting"], grids["simplified"], atol=1e-4)
    assert {n for n, m in SENSOR_MODELS.items() if m.needs_covariance} == {"uncertainty", "case4"}
    parser = build_parser()
    serve = parser._subparsers._group_actions[0].choices["serve"]  # type: ignore[union-attr]
    model_flag = next(a for a in serve._actions if "--model" in a.option_strings)
    assert tuple(model_flag.choices) == SENSOR_MODEL_NAMES


def test_uncertainty_at_zero_covariance_maps_as_halting_through_the_mapper() -> None:
    """The mission's update reduces to the conventional one at zero pose covariance (docs/sensor_model.md
    §4), through the whole mapper: local grids, fusion and all. The office stream puts sensors at exact
    multiples of 15 deg, so cell centres fall on the cone's edge; the two kernels must put such a cell on
    the same side (they once disagreed in 958 cells by up to 0.10 log-odds after 300 scans)."""
    sim = SimRobot("r1", "office", sensors="p3dx16", map_id="m", seed=1)
    config = sim.config()
    zero = {"pose_covariance": [0.0] * 9}
    obs = [Observation(k + 1, "r1", "m", config, sim.next_scan().model_copy(update=zero)) for k in range(300)]
    grids = []
    for model in ("halting", "uncertainty"):
        service = MapperService(MapperSettings(model=model))  # type: ignore[arg-type]
        service.apply(obs)
        grids.append(service.get_map("m").read_region((0.0, 0.0, 12.0, 9.0), 10**6)[0].astype(np.float64))
    halting, uncertain = grids
    assert (np.abs(halting) > 1.0).sum() > 1000  # walls and free space to compare
    # What is left is float rounding: the two kernels order the same arithmetic differently.
    assert np.abs(halting - uncertain).max() < 0.01


def test_a_failing_kernel_chunk_leaves_its_robots_unfused_and_the_others_fused(monkeypatch: pytest.MonkeyPatch) -> None:
    """The fusions overlap the kernels (ScanIntegrator._integrate_and_fuse): when one robot's kernels fail,
    the robots of other chunks are still fused, that robot is not, and the error reaches the caller."""
    from services.mapper.integration import ScanIntegrator

    obs = [o for k in range(4) for o in observations("a", f"r{k}", 3, 20 + k)]
    obs.sort(key=lambda o: (o.scan.seq, o.robot_id))
    service = MapperService(MapperSettings(model="halting", integrate_threads=2))
    real = ScanIntegrator._integrate_parts

    def failing(self: ScanIntegrator, state: object, grid: object, g: object) -> int:
        if getattr(grid, "robot_id", None) == "r2" and getattr(g, "parts", None):
            raise RuntimeError("kernel failed")
        return real(self, state, grid, g)  # type: ignore[arg-type]

    monkeypatch.setattr(ScanIntegrator, "_integrate_parts", failing)
    with pytest.raises(RuntimeError, match="kernel failed"):
        service.apply(obs)
    fused = {rid: grid.stats.fusions for rid, grid in service.get_map("a").locals.items()}
    assert fused["r2"] == 0 and all(fused[r] > 0 for r in ("r0", "r1", "r3")), fused
    service.stop()
