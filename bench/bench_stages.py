"""Per-stage cost of one scan, in microseconds and share of the whole, for one process and for each role.

The same recorded stream as bench/bench_e2e.py (robots at 16 Hz driving the office world with the
P3-DX ring, 16 readings a scan, rate limit on) goes through the server's own code, one stage at a
time, on one thread: wire decode, validation, journal append and commit, ack encode and publish,
release; the observation encode/decode between the ingest and mapper roles (multi-process topology);
then the mapper's ``apply`` in the batches the worker sees, with each of its stages timed by
wrapping the function that does it (pose tracking, scan prep, kernel wrapper, kernel, assembly, line
returns, trajectories, fusion, dynamic layer, accounting, publish). ``other`` is what is left of the
mapper's time: the Python glue of its per-scan loop. Wrapping costs about 0.3 us a call; the table
is for comparing changes, so keep the command the same:

    .venv/bin/python bench/bench_stages.py [--model default] [--robots 188] [--seconds 4] [--batch 512]
        [--repeat 3] [--dynamic]

Each stage's figure is the median over ``--repeat`` runs of a fresh server state. The garbage collector
runs as in the servers (services/runtime/heap.py: start-up state frozen, collections spaced out), also on
older commits, so the table compares code; ``--python-gc`` keeps Python's settings, under which every
stage that keeps objects alive pays for collections (the observation decode 26-35 us a scan instead of
12-14).
"""

from __future__ import annotations

import argparse
import functools
import gc
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

ROBOT_HZ = 16.0
TRACKS = 4


class Stopwatch:
    """Accumulates the wall time of wrapped callables per label (nested calls of one label count once)."""

    def __init__(self) -> None:
        self.ns: dict[str, int] = defaultdict(int)
        self._depth: dict[str, int] = defaultdict(int)
        self._undo: list[tuple[Any, str, Any]] = []

    def wrap(self, owner: Any, name: str, label: str) -> None:
        if not hasattr(owner, name):  # another version of the code (the bench runs on older commits too)
            return
        original = owner.__dict__[name] if isinstance(owner, type) else getattr(owner, name)
        is_static = isinstance(original, staticmethod)
        fn = original.__func__ if is_static else original

        @functools.wraps(fn)
        def timed(*args: Any, **kwargs: Any) -> Any:
            if self._depth[label]:
                return fn(*args, **kwargs)
            self._depth[label] += 1
            t0 = time.perf_counter_ns()
            try:
                return fn(*args, **kwargs)
            finally:
                self.ns[label] += time.perf_counter_ns() - t0
                self._depth[label] -= 1

        setattr(owner, name, staticmethod(timed) if is_static else timed)
        self._undo.append((owner, name, original))

    def restore(self) -> None:
        for owner, name, original in reversed(self._undo):
            setattr(owner, name, original)
        self._undo.clear()


def record_stream(robots: int, seconds: float) -> tuple[list[tuple[str, str, bytes]], list[Any]]:
    """[(robot_id, kind, payload)] in publish order (configs first) and the decoded scans."""
    from clients.sim.robot import SimRobot
    from schemas.codec import encode

    pool_len = int(ROBOT_HZ * seconds) + 2
    sims = [SimRobot(f"track{k}", "office", route=k % 3, sensors="p3dx16", seed=k, rate_hz=ROBOT_HZ,
                     start_index=k) for k in range(TRACKS)]
    pools = [[sim.next_scan() for _ in range(pool_len)] for sim in sims]
    msgs: list[tuple[str, str, bytes]] = []
    for r in range(robots):
        cfg = sims[r % TRACKS].config().model_copy(update={"robot_id": f"bench{r}"})
        msgs.append((f"bench{r}", "config", encode(cfg)))
    stamp = time.time_ns()
    for step in range(pool_len):
        for r in range(robots):
            base = pools[r % TRACKS][step]
            scan = base.model_copy(update={"robot_id": f"bench{r}", "epoch": 1, "seq": step,
                                           "stamp_ns": stamp + step * 62_500_000 + r})
            msgs.append((f"bench{r}", "scan", encode(scan)))
    return msgs, []


@contextmanager
def timed(ns: dict[str, int], label: str) -> Iterator[None]:
    t0 = time.perf_counter_ns()
    yield
    ns[label] += time.perf_counter_ns() - t0


def ingest_stages(msgs: list[tuple[str, str, bytes]], batch: int, tmp: Path) -> tuple[dict[str, int], list[Any]]:
    """The ingest worker's steps, each timed over the whole stream; returns (ns per stage, released)."""
    import zenoh

    from schemas.codec import decode, encode
    from schemas.keys import KeySpace
    from schemas.wire import Scan
    from schemas.zenoh_conf import zenoh_config_json5
    from services.ingest.journal import Journal
    from services.ingest.service import IngestService
    from services.ingest.state import IngestState

    ns: dict[str, int] = defaultdict(int)
    for _robot_id, kind, payload in msgs:  # the decode alone, as a share of validation
        if kind == "scan":
            with timed(ns, "wire decode"):
                decode(payload, Scan)
    state = IngestState()
    journal = Journal(tmp / "journal.sqlite3")
    keys = KeySpace()
    released_all: list[Any] = []
    # A real zenoh session: the ack's put is what the worker pays (no subscriber: the robot's side is not timed).
    with zenoh.open(zenoh.Config.from_json5(zenoh_config_json5("peer", listen=[]))) as session:
        service = IngestService(session, keys, journal, lambda obs: None)
        now = time.time()
        for lo in range(0, len(msgs), batch):
            chunk = msgs[lo : lo + batch]
            with timed(ns, "validation (incl. decode)"):
                outcomes = [state.handle(r, k, p, now) for r, k, p in chunk]
                entries = state.pending_entries
            with timed(ns, "journal append+commit"):
                jseqs = journal.append(entries)
            with timed(ns, "release"):
                released = state.commit(jseqs)
            with timed(ns, "ack encode+put"):
                service._state = state
                for robot_id, ack in service._acks(outcomes):
                    session.put(keys.robot(robot_id, "ack"), encode(ack))
            released_all.extend(released)
            assert all(o.reject is None for o in outcomes), "the recorded stream must be accepted"
    journal.close()
    ns["validation"] = ns.pop("validation (incl. decode)") - ns["wire decode"]
    return ns, released_all


def transport_stages(released: list[Any], batch: int) -> dict[str, int]:
    """The ingest -> mapper frames of the multi-process topology: encode at the ingest, decode at the mapper."""
    from services.runtime.transport import decode_observations, encode_observations, observation_blobs

    ns: dict[str, int] = defaultdict(int)
    cache: dict[int, Any] = {}
    configs: dict[bytes, Any] = {}
    for lo in range(0, len(released), batch):
        chunk = released[lo : lo + batch]
        with timed(ns, "observation encode (ingest role)"):
            payload = encode_observations("default", lo, (observation_blobs(o, cache) for o in chunk))
        with timed(ns, "observation decode (mapper role)"):
            decode_observations(payload, configs)
    return ns


MAPPER_STAGES: list[tuple[str, str, str]] = [
    # (module or class path, attribute, label); a path missing at a commit is skipped, so the table runs on
    # older commits too (before the split of services/mapper/service.py, the features/fusion renames).
    ("services.mapper.service:MapperService", "_track", "pose tracking"),
    ("services.mapper.integration:ScanIntegrator", "_track", "pose tracking"),
    ("services.mapper.service:MapperService", "_relative_cov", "pose tracking"),
    ("services.mapper.integration:ScanIntegrator", "_relative_cov", "pose tracking"),
    ("services.mapper.service", "sensor_covariances", "pose tracking"),  # older commits
    ("services.mapper.integration", "sensor_covariances", "pose tracking"),  # older commits
    ("services.mapper.service", "prepare_scan", "scan prep"),
    ("services.mapper.integration", "prepare_scan", "scan prep"),
    ("services.mapper.service", "uncertain_scan", "scan prep"),  # also the sensor covariances
    ("services.mapper.integration", "uncertain_scan", "scan prep"),  # also the sensor covariances
    ("services.mapper.integration", "uncertain_scan_packed", "scan prep"),  # also the line and IR rows
    ("services.mapper.service", "integrate_readings_uncertain", "kernel wrapper"),
    ("services.mapper.integration", "integrate_readings_uncertain", "kernel wrapper"),
    ("services.mapper.service", "integrate_mapper_readings", "kernel wrapper"),
    ("services.mapper.integration", "integrate_mapper_readings", "kernel wrapper"),
    ("services.mapper.service", "integrate_readings", "kernel wrapper"),
    ("services.mapper.integration", "integrate_readings", "kernel wrapper"),
    ("services.mapper.kernels_uncertain", "_update_uncertain", "kernel"),
    ("services.mapper.kernels", "_update_halting", "kernel"),
    ("services.mapper.kernels", "_update_simplified", "kernel"),
    ("services.mapper.service:MapperService", "_fuse", "assembly"),
    ("services.mapper.integration:ScanIntegrator", "_fuse", "assembly"),
    ("services.mapper.service:MapperService", "_feed_lines", "line returns"),
    ("services.mapper.integration:ScanIntegrator", "_feed_lines", "line returns"),
    ("services.mapper.map_features:Trajectories", "note", "trajectories"),
    ("services.mapper.features:Trajectories", "note", "trajectories"),
    ("services.mapper.service", "integrate_scan", "fusion"),
    ("services.mapper.integration", "integrate_scan", "fusion"),
    ("services.mapper.service", "integrate_ir", "fusion"),
    ("services.mapper.integration", "integrate_ir", "fusion"),
    ("services.mapper.service", "integrate_scan_layers", "dynamic layer"),
    ("services.mapper.integration", "integrate_scan_layers", "dynamic layer"),
    ("services.mapper.service:MapperService", "_holds", "accounting"),
    ("services.mapper.integration:ScanIntegrator", "_holds", "accounting"),
    ("services.mapper.service:MapperService", "_decided", "accounting"),
    ("services.mapper.integration:ScanIntegrator", "_decided", "accounting"),
    ("services.mapper.service:MapperService", "_skipped", "accounting"),
    ("services.mapper.integration:ScanIntegrator", "_skipped", "accounting"),
    ("services.mapper.map_state:MapState", "publish_accounts", "publish"),
    ("services.mapper.map_state:MapState", "flush_changes", "publish"),
    ("services.mapper.map_state:MapState", "publish", "publish"),
]
# A stage timed inside another: subtracted from its parent so each row is exclusive.
PARENT = {"kernel": "kernel wrapper"}


def _owner(path: str) -> Any:
    import importlib

    module, _, cls = path.partition(":")
    try:
        mod = importlib.import_module(module)
    except ImportError:
        return None
    return getattr(mod, cls, None) if cls else mod


def mapper_stages(released: list[Any], model: str, batch: int, dynamic: bool) -> dict[str, int]:
    from services.mapper.service import MapperService, MapperSettings

    # One thread: the table is what each stage costs, not how the kernel calls overlap (older commits have
    # no such setting).
    one: dict[str, Any] = {"integrate_threads": 1} if "integrate_threads" in MapperSettings.__dataclass_fields__ else {}
    settings = MapperSettings(**one) if model == "default" else MapperSettings(model=model, **one)  # type: ignore[arg-type]
    if dynamic:
        settings = MapperSettings(model=settings.model, dynamic_maps=("*",), **one)
    mapper = MapperService(settings)
    watch = Stopwatch()
    for path, attr, label in MAPPER_STAGES:
        watch.wrap(_owner(path), attr, label)
    total = 0
    try:
        for lo in range(0, len(released), batch):
            chunk = released[lo : lo + batch]
            t0 = time.perf_counter_ns()
            mapper.apply(chunk)
            total += time.perf_counter_ns() - t0
    finally:
        watch.restore()
    ns = dict(watch.ns)
    for child, parent in PARENT.items():
        if child in ns and parent in ns:
            ns[parent] -= ns[child]
    ns["other (per-scan Python glue)"] = total - sum(ns.values())
    return ns


def warm(model: str) -> None:
    import numpy as np

    from services.mapper.sensor_model import SonarModelParams
    from services.mapper.service import MapperSettings
    from services.mapper.tiles import TileMap
    from services.mapper.update import integrate_readings
    from services.mapper.update_uncertain import integrate_readings_uncertain

    name = MapperSettings().model if model == "default" else model
    if name in ("uncertainty", "case4"):
        integrate_readings_uncertain(TileMap(0.05), name, np.zeros((1, 3)), np.eye(3)[None] * 1e-4,  # type: ignore[arg-type]
                                     np.array([2.0]), np.array([True]), 0.5, 0.15, 5.0, SonarModelParams())
    else:
        integrate_readings(TileMap(0.05), name, np.zeros((1, 3)), np.array([2.0]), np.array([True]),  # type: ignore[arg-type]
                           0.5, 0.15, 5.0, SonarModelParams())


def server_heap() -> None:
    """The collector settings of the server processes (after start-up, as `sonarmap serve` applies them)."""
    try:
        from services.runtime.heap import settle_heap
    except ImportError:  # a commit from before heap.py: the same settings, so the table compares code
        gc.collect()
        gc.freeze()
        gc.set_threshold(20_000, 50, 100)
    else:
        settle_heap()


def print_table(title: str, rows: dict[str, float], scans: int) -> None:
    whole = sum(rows.values())
    print(f"\n{title}: {whole / scans:8.1f} us/scan ({scans / whole * 1e6:,.0f} scans/s on one core)")
    print(f"  {'stage':34} {'us/scan':>8} {'share':>6}")
    for label, us in sorted(rows.items(), key=lambda kv: -kv[1]):
        print(f"  {label:34} {us / scans:8.1f} {us / whole:6.1%}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="default", choices=["default", "halting", "simplified", "uncertainty",
                                                                "case4"])
    parser.add_argument("--robots", type=int, default=188, help="robots at 16 Hz (188 = 3,000 scans/s)")
    parser.add_argument("--seconds", type=float, default=4.0, help="seconds of the stream per robot")
    parser.add_argument("--batch", type=int, default=512, help="messages per ingest batch and mapper apply")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--dynamic", action="store_true", help="maps with the dynamic layer")
    parser.add_argument("--python-gc", action="store_true", help="keep Python's collector settings")
    args = parser.parse_args()
    from services.mapper.service import MapperSettings

    model = MapperSettings().model if args.model == "default" else args.model
    warm(args.model)
    msgs, _ = record_stream(args.robots, args.seconds)
    scans = sum(1 for _, k, _ in msgs if k == "scan")
    if not args.python_gc:
        server_heap()
    print(f"model={model}{' +dynamic' if args.dynamic else ''} robots={args.robots} scans={scans} "
          f"(16 readings each) batch={args.batch} repeat={args.repeat} gc={'python' if args.python_gc else 'server'}")
    runs: dict[str, list[dict[str, int]]] = defaultdict(list)
    for _ in range(args.repeat):
        with tempfile.TemporaryDirectory() as tmp:
            ingest_ns, released = ingest_stages(msgs, args.batch, Path(tmp))
        runs["ingest"].append(ingest_ns)
        runs["transport"].append(transport_stages(released, args.batch))
        runs["mapper"].append(mapper_stages(released, args.model, args.batch, args.dynamic))

    def median(role: str) -> dict[str, float]:
        labels = {k for r in runs[role] for k in r}
        return {k: statistics.median(r.get(k, 0) for r in runs[role]) / 1e3 for k in labels}

    ingest, transport, mapper = median("ingest"), median("transport"), median("mapper")
    print_table("one process (sonarmap serve: ingest + mapper threads)", {**ingest, **mapper}, scans)
    print_table("role ingest (sonarmap ingest)", {**ingest, "observation encode (ingest role)":
                                                 transport["observation encode (ingest role)"]}, scans)
    print_table("role mapper (sonarmap mapper)", {**mapper, "observation decode (mapper role)":
                                                 transport["observation decode (mapper role)"]}, scans)
    kernel = mapper.get("kernel", 0.0)
    print(f"\nkernel (jitted, GIL released) {kernel / scans:.1f} us/scan; everything else in the mapper "
          f"{(sum(mapper.values()) - kernel) / scans:.1f} us/scan holds the GIL")


if __name__ == "__main__":
    main()
