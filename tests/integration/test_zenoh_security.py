"""``sonarmap secure-config`` over a real router and real client sessions (issue 6, item 3).

Three deployments, each with its own router: passwords only, TLS client certificates plus passwords,
TLS client certificates only. In each: every bad identity is refused (the session does not open, or
what it sends reaches no one), and the access-control matrix holds, checked on the receiving side
(a denied put raises nothing on the publisher, docs/zenoh.md). Absence is shown without sleeping: after
the puts that must vanish, a sentinel that must arrive follows them through the router, which
forwards each link's messages in order, so once the sentinel is in, nothing denied is still on its
way (only a bad identity's own link gets a short drain, its sentinel cannot share that link). Last,
the whole server (router, ingest, mapper, api as processes) with a robot, under TLS and the ACL.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import zenoh

from clients.fleet import FleetSettings, make_robots
from clients.robot import RobotClient
from schemas.keys import KeySpace
from services.commands.secure_config import add_secure_config, issue, load_or_create_ca
from tests.integration.procs import ROOT, RoleProcess, free_port, wait_until

pytestmark = pytest.mark.integration

K = KeySpace()
N = 20
MODES = {"passwords": [], "tls+passwords": ["--tls"], "tls": ["--tls", "--no-passwords"]}


def secure_config(*argv: str) -> None:
    parser = argparse.ArgumentParser()
    add_secure_config(parser.add_subparsers())
    args = parser.parse_args(["secure-config", *argv])
    assert args.func(args) == 0


def client_dict(path: Path) -> dict[str, Any]:
    """A generated client config as a dict (JSON after its ``//`` comment lines)."""
    body = "\n".join(line for line in path.read_text().splitlines() if not line.startswith("//"))
    conf: dict[str, Any] = json.loads(body)
    return conf


def open_conf(conf: dict[str, Any]) -> zenoh.Session:
    return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))


@dataclass
class Deployment:
    mode: str
    out: Path
    port: int

    def conf(self, name: str) -> dict[str, Any]:
        kind = "services" if name in ("ingest", "mapper", "api") else "robots"
        return client_dict(self.out / kind / name / "zenoh.json5")

    def session(self, name: str) -> zenoh.Session:
        return open_conf(self.conf(name))


@pytest.fixture(scope="module", params=list(MODES))
def deployment(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Deployment]:
    mode: str = request.param
    out = tmp_path_factory.mktemp(mode.replace("+", "-"))
    port = free_port()
    secure_config("--out", str(out), "--robots", "r1,r2", "--listen", f"tcp/127.0.0.1:{port}", *MODES[mode])
    router = RoleProcess("router", ["--zenoh-config", str(out / "router" / "router.json5")]).start(60)
    try:
        yield Deployment(mode, out, port)
    finally:
        router.stop()


class Inbox:
    """Samples received by a subscriber callback (hands them on only, as callbacks must)."""

    def __init__(self) -> None:
        self.items: list[tuple[str, bytes]] = []
        self._cond = threading.Condition()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._cond:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))
            self._cond.notify_all()

    def count(self, key: str | None = None, tag: bytes = b"") -> int:
        with self._cond:
            return sum(1 for k, p in self.items if (key is None or k == key) and p.startswith(tag))

    def keys(self) -> set[str]:
        with self._cond:
            return {k for k, _ in self.items}

    def wait_for(self, payload: bytes, timeout_s: float = 10.0) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not any(p == payload for _, p in self.items):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True


def matched(pub: zenoh.Publisher, timeout_s: float = 5.0) -> bool:
    return wait_until(lambda: pub.matching_status.matching, timeout_s, 0.01)  # type: ignore[attr-defined]


def burst(session: zenoh.Session, key: str, tag: bytes, *, allowed: bool = False, n: int = N) -> None:
    """n puts with BLOCK: if they vanish, the ACL dropped them, not a full queue."""
    pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    # A route to a subscriber first; a denied key may never get one: put anyway after a short wait.
    assert matched(pub, 5.0 if allowed else 0.3) or not allowed, f"no route for {key}"
    for i in range(n):
        pub.put(tag + str(i).encode())
    pub.undeclare()  # type: ignore[no-untyped-call]


def sentinel(session: zenoh.Session, key: str, payload: bytes, inbox: Inbox) -> None:
    pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    assert matched(pub), f"no route for {key}"
    pub.put(payload)
    assert inbox.wait_for(payload), f"sentinel on {key} not delivered"
    pub.undeclare()  # type: ignore[no-untyped-call]


# ------------------------------------------------------------------------------------- the generated files


def test_generated_files_modes_and_loopback(tmp_path: Path) -> None:
    secure_config("--out", str(tmp_path), "--robots", "r1,r2", "--services", "ingest,mapper-a,api1", "--tls")
    secrets_ = [tmp_path / "router" / "users.txt", tmp_path / "ca" / "ca-key.pem",
                *[tmp_path / b / n / f for b, n in [("robots", "r1"), ("robots", "r2"), ("services", "ingest"),
                                                    ("services", "mapper-a"), ("services", "api1")]
                  for f in ("zenoh.json5", "key.pem")], tmp_path / "router" / "key.pem"]
    for path in secrets_:
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o600, path
    router = zenoh.Config.from_file(str(tmp_path / "router" / "router.json5"))
    assert json.loads(router.get_json("listen/endpoints")) == ["tls/127.0.0.1:7447"]
    assert json.loads(router.get_json("scouting/multicast/enabled")) is False
    acl = json.loads(router.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    r1_subject = {k: v for k, v in {s["id"]: s for s in acl["subjects"]}["r1"].items() if v is not None}
    assert r1_subject == {"id": "r1", "usernames": ["r1"], "cert_common_names": ["r1"]}
    users = dict(line.split(":", 1) for line in (tmp_path / "router" / "users.txt").read_text().splitlines())
    assert sorted(users) == ["api1", "ingest", "mapper-a", "r1", "r2"] and all(len(p) >= 32 for p in users.values())
    r1 = client_dict(tmp_path / "robots" / "r1" / "zenoh.json5")
    assert r1["mode"] == "client" and r1["listen"]["endpoints"] == []
    assert r1["scouting"] == {"multicast": {"enabled": False}, "gossip": {"enabled": False}}
    assert r1["transport"]["link"]["tls"]["enable_mtls"] is True
    # Adding a robot keeps the CA and everyone's password: deployed robots keep working.
    ca = (tmp_path / "ca" / "ca.pem").read_bytes()
    secure_config("--out", str(tmp_path), "--robots", "r1,r2,r3", "--services", "ingest,mapper-a,api1", "--tls")
    again = dict(line.split(":", 1) for line in (tmp_path / "router" / "users.txt").read_text().splitlines())
    assert (tmp_path / "ca" / "ca.pem").read_bytes() == ca and {u: again[u] for u in users} == users
    with pytest.raises(SystemExit, match="must start with"):
        secure_config("--out", str(tmp_path / "x"), "--robots", "r1", "--services", "planner")
    with pytest.raises(SystemExit, match="unique"):
        secure_config("--out", str(tmp_path / "x"), "--robots", "r1,ingest")


def test_committed_example_is_what_the_command_writes(tmp_path: Path) -> None:
    example = Path(__file__).resolve().parents[2] / "deploy" / "secure" / "example"
    secure_config("--out", str(tmp_path), "--robots", "r1,r2", "--tls", "--install-dir", "/etc/sonarmap/secure")
    for path in sorted(example.rglob("*.json5")):
        made = client_dict(tmp_path / path.relative_to(example))
        usrpwd = made.get("transport", {}).get("auth", {}).get("usrpwd", {})
        if "password" in usrpwd:
            usrpwd["password"] = "GENERATED"
        assert client_dict(path) == made, path


# ------------------------------------------------------------------------------------- bad identities


def bad_identities(dep: Deployment, other_ca: Path, stranger: Path) -> dict[str, dict[str, Any]]:
    r1 = dep.conf("r1")
    cases: dict[str, dict[str, Any]] = {}
    if dep.mode != "tls":
        password = r1["transport"]["auth"]["usrpwd"]["password"]
        for name, usrpwd in [("wrong password", {"user": "r1", "password": "not-the-password-" + "x" * 20}),
                             ("unknown user", {"user": "r9", "password": password}), ("no credentials", None)]:
            conf = json.loads(json.dumps(r1))
            if usrpwd is None:
                del conf["transport"]["auth"]
            else:
                conf["transport"]["auth"]["usrpwd"] = usrpwd
            cases[name] = conf
    if dep.mode != "passwords":
        tls = r1["transport"]["link"]["tls"]

        def with_tls(**edits: Any) -> dict[str, Any]:
            conf: dict[str, Any] = json.loads(json.dumps(r1))
            conf["transport"]["link"]["tls"] = {**tls, **edits}
            return conf

        cases["no client certificate"] = with_tls(enable_mtls=False, connect_certificate=None, connect_private_key=None)
        cases["certificate from another CA"] = with_tls(
            connect_certificate=str(other_ca / "robots" / "r1" / "cert.pem"),
            connect_private_key=str(other_ca / "robots" / "r1" / "key.pem"))
        cases["plain tcp to the TLS port"] = {**with_tls(), "connect": {"endpoints": [f"tcp/127.0.0.1:{dep.port}"]}}
        # Same CA, a name the ACL does not know (a robot removed from --robots), or r1's password
        # with r2's certificate: the handshake succeeds, the ACL must leave it mute.
        mixed = dep.mode == "tls+passwords"
        label = "r1's password with r2's certificate" if mixed else "certificate of an unknown name"
        cert_dir = dep.out / "robots" / "r2" if mixed else stranger
        cases[label] = with_tls(connect_certificate=str(cert_dir / "cert.pem"),
                                connect_private_key=str(cert_dir / "key.pem"))
    return cases


def test_every_bad_identity_is_refused(deployment: Deployment, tmp_path: Path) -> None:
    other = tmp_path / "other"
    secure_config("--out", str(other), "--robots", "r1", "--tls", "--listen", f"tcp/127.0.0.1:{deployment.port}")
    stranger = tmp_path / "stranger"
    if deployment.mode == "tls":
        issue(load_or_create_ca(deployment.out / "ca", 30), stranger, "r9", None, 30)
    outcomes: dict[str, str] = {}
    with deployment.session("ingest") as ingest, deployment.session("r1") as r1:
        inbox = Inbox()
        ingest.declare_subscriber(K.all_robots("scan"), inbox)
        ingest.declare_subscriber(K.all_robots("config"), inbox)
        for name, conf in bad_identities(deployment, other, stranger).items():
            try:
                bad = open_conf(conf)
            except zenoh.ZError:
                outcomes[name] = "refused"
                continue
            with bad:
                for key in (K.robot("r1", "scan"), K.robot("r1", "config"), K.robot("r2", "scan")):
                    burst(bad, key, b"bad")
                # The bad link and r1's are different links: after r1's sentinel, drain briefly.
                sentinel(r1, K.robot("r1", "scan"), f"sentinel {name}".encode(), inbox)
                time.sleep(0.3)
            outcomes[name] = f"opened, {inbox.count(tag=b'bad')} delivered"
    expected = dict.fromkeys(bad_identities(deployment, other, stranger), "refused")
    for muted in ("r1's password with r2's certificate", "certificate of an unknown name"):
        if muted in expected:
            expected[muted] = "opened, 0 delivered"
    assert outcomes == expected
    assert inbox.count(tag=b"bad") == 0


# ------------------------------------------------------------------------------------- the ACL matrix


def test_acl_matrix(deployment: Deployment) -> None:
    got: dict[str, int] = {}
    with contextlib.ExitStack() as stack:
        s = {n: stack.enter_context(deployment.session(n)) for n in ("ingest", "mapper", "api", "r1", "r2")}
        # r1 listens on a second session of its own: a session hands its own puts to its own
        # subscribers without the router, which would count r1's forgeries as received.
        r1_ears = stack.enter_context(deployment.session("r1"))
        at_ingest, at_mapper, at_r1, at_r2 = Inbox(), Inbox(), Inbox(), Inbox()
        for kind in ("scan", "config"):
            s["ingest"].declare_subscriber(K.all_robots(kind), at_ingest)
        s["mapper"].declare_subscriber(K.observations("*"), at_mapper)
        for key in (K.robot("r1", "ack"), K.robot("r2", "ack"), K.robot("r2", "reject"), K.observations("*"),
                    K.map_changes("*"), f"{K.root}/**"):
            r1_ears.declare_subscriber(key, at_r1)  # only r1/ack is allowed
        s["r2"].declare_subscriber(K.robot("r2", "ack"), at_r2)
        s["r2"].declare_subscriber(K.robot("r2", "reject"), at_r2)

        # A robot publishes under its own keys, and under no one else's.
        burst(s["r1"], K.robot("r1", "scan"), b"own", allowed=True)
        burst(s["r1"], K.robot("r1", "config"), b"own", allowed=True)
        for key in (K.robot("r2", "scan"), K.robot("r2", "config")):
            burst(s["r1"], key, b"forged")
        burst(s["r1"], K.robot("r2", "ack"), b"forged")  # an ack in r2's name
        burst(s["r1"], K.observations("lab"), b"forged")  # straight into a map, past the ingest
        sentinel(s["r1"], K.robot("r1", "scan"), b"r1 done", at_ingest)
        sentinel(s["ingest"], K.robot("r2", "ack"), b"ingest ack", at_r2)
        sentinel(s["ingest"], K.observations("lab"), b"ingest obs", at_mapper)
        got["r1 -> r1/scan at ingest"] = at_ingest.count(K.robot("r1", "scan"), b"own")
        got["r1 -> r1/config at ingest"] = at_ingest.count(K.robot("r1", "config"), b"own")
        got["r1 -> r2/scan at ingest"] = at_ingest.count(K.robot("r2", "scan"))
        got["r1 -> r2/config at ingest"] = at_ingest.count(K.robot("r2", "config"))
        got["r1 -> r2/ack at r2"] = at_r2.count(tag=b"forged")
        got["r1 -> maps/lab/observations at mapper"] = at_mapper.count(tag=b"forged")

        # Acks and rejects reach their own robot only; r1 reads nothing of r2's nor the maps'.
        burst(s["ingest"], K.robot("r2", "ack"), b"ack", allowed=True)
        burst(s["ingest"], K.robot("r2", "reject"), b"reject", allowed=True)
        burst(s["ingest"], K.observations("lab"), b"obs", allowed=True)
        sentinel(s["ingest"], K.robot("r1", "ack"), b"r1 ack", at_r1)
        got["ingest -> r2/ack at r2"] = at_r2.count(K.robot("r2", "ack"), b"ack")
        got["ingest -> r2/reject at r2"] = at_r2.count(K.robot("r2", "reject"), b"reject")
        got["ingest -> maps/lab/observations at mapper"] = at_mapper.count(tag=b"obs")
        got["r1 hears r2's acks, rejects, observations"] = len(at_r1.keys() - {K.robot("r1", "ack")})

        # A robot serves no queries and asks none; the ingest's own queryable answers the api.
        fake = s["r1"].declare_queryable(K.ingest_query("*"), lambda q: q.reply(K.ingest_query("health"), b"fake"))
        fake_map = s["r1"].declare_queryable(K.map_query("lab", "*"), lambda q: q.reply(K.map_query("lab", "summary"),
                                                                                          b"fake"))
        real = s["ingest"].declare_queryable(K.ingest_query("*"), lambda q: q.reply(K.ingest_query("health"), b"real"))

        def replies(session: zenoh.Session, selector: str) -> list[bytes]:
            return [r.ok.payload.to_bytes() for r in session.get(selector, timeout=2.0, target=zenoh.QueryTarget.ALL,
                                                                 consolidation=zenoh.ConsolidationMode.NONE)
                    if r.ok is not None]

        assert wait_until(lambda: b"real" in replies(s["api"], K.ingest_query("health")), 5.0, 0.05)
        got["api -> ingest/q/health: fake replies"] = replies(s["api"], K.ingest_query("health")).count(b"fake")
        got["api -> maps/lab/q/summary: replies"] = len(replies(s["api"], K.map_query("lab", "summary")))
        got["r2 -> ingest/q/health: replies"] = len(replies(s["r2"], K.ingest_query("health")))
        for q in (fake, fake_map, real):
            q.undeclare()  # type: ignore[no-untyped-call]

        # Liveliness: a robot declares its own token, not another's.
        tokens = [s["r1"].liveliness().declare_token(K.robot(r, "alive")) for r in ("r1", "r2")]

        def alive() -> list[str]:
            return sorted(str(r.ok.key_expr) for r in s["ingest"].liveliness().get(K.all_robots("alive"), timeout=2.0)
                          if r.ok is not None)

        assert wait_until(lambda: K.robot("r1", "alive") in alive(), 5.0, 0.05), alive()
        got["alive tokens seen by ingest"] = len(alive())
        for t in tokens:
            t.undeclare()  # type: ignore[no-untyped-call]
    assert got == {
        "r1 -> r1/scan at ingest": N, "r1 -> r1/config at ingest": N,
        "r1 -> r2/scan at ingest": 0, "r1 -> r2/config at ingest": 0, "r1 -> r2/ack at r2": 0,
        "r1 -> maps/lab/observations at mapper": 0,
        "ingest -> r2/ack at r2": N, "ingest -> r2/reject at r2": N, "ingest -> maps/lab/observations at mapper": N,
        "r1 hears r2's acks, rejects, observations": 0,
        "api -> ingest/q/health: fake replies": 0, "api -> maps/lab/q/summary: replies": 0,
        "r2 -> ingest/q/health: replies": 0, "alive tokens seen by ingest": 1,
    }


# ------------------------------------------------------------------------------------- end to end


@pytest.mark.slow
def test_server_and_robot_under_tls_and_acl(tmp_path: Path) -> None:
    """Scans go robot -> ingest (acked) -> journal; a mapper started later catches up through the
    ingest's queryable, then takes live observations; the api reads the mapper and the ingest."""
    from services.api.auth import ensure_store  # HTTP keys (issue 6 item 4), as procs.Topology does

    out, data, keys = tmp_path / "secure", tmp_path / "data", tmp_path / "api-keys.json"
    port = free_port()
    secure_config("--out", str(out), "--robots", "r1,r2,s1,s2", "--tls", "--listen", f"tcp/127.0.0.1:{port}")
    svc = {n: str(out / "services" / n / "zenoh.json5") for n in ("ingest", "mapper", "api")}
    [sim] = make_robots(FleetSettings(connect=(), robots=1, robot_prefix="r", map_id="lab", seed=3))
    scans = sim.scans(80)
    procs = [RoleProcess("router", ["--zenoh-config", str(out / "router" / "router.json5")]),
             RoleProcess("ingest", ["--zenoh-config", svc["ingest"], "--data-dir", str(data)])]
    late = [RoleProcess("mapper", ["--zenoh-config", svc["mapper"], "--data-dir", str(data)]),
            RoleProcess("api", ["--zenoh-config", svc["api"], "--http-port", "0", "--api-keys", str(keys)])]
    _, late[1].admin_key = ensure_store(keys)
    started: list[RoleProcess] = []
    try:
        for p in procs:
            started.append(p.start(120))
        # `sonarmap sim --secure`: each simulated robot under its own certificate and password ...
        sim_cmd = [sys.executable, "-m", "services.commands.cli", "sim", "--secure", str(out), "--robot-prefix", "s",
                   "--map-id", "lab2", "--duration", "3", "--speedup", "5"]
        run = subprocess.run([*sim_cmd, "--robots", "2"], cwd=ROOT, capture_output=True, text=True, timeout=120,
                             check=False)
        assert run.returncode == 0 and "sent 60 scans, 0 unacked, 0 refused" in run.stdout, run.stdout + run.stderr
        # ... and a robot without an identity in the directory is named, not started.
        run = subprocess.run([*sim_cmd, "--robots", "3"], cwd=ROOT, capture_output=True, text=True, timeout=120,
                             check=False)
        assert run.returncode != 0 and "robots/s3/zenoh.json5" in run.stderr, run.stdout + run.stderr
        with open_conf(client_dict(out / "robots" / "r1" / "zenoh.json5")) as session:
            robot = RobotClient(session, sim.config())
            for scan in scans[:40]:
                robot.send_scan(scan)
            assert robot.flush(60.0), f"{robot.unacked} unacked"
            for p in late:
                started.append(p.start(180))
            api = late[1]
            for scan in scans[40:]:
                robot.send_scan(scan)
            assert robot.flush(60.0), f"{robot.unacked} unacked"
            assert robot.rejects == [] and robot.acked_seq == len(scans) - 1
            robot.close()

        def integrated() -> int | None:
            maps = {m["map_id"]: m for m in api.get_json("/v1/maps")["maps"]}
            count: int | None = maps.get("lab", {}).get("scans_integrated")
            return count

        assert wait_until(lambda: integrated() == len(scans), 60.0), integrated()
        robots = {r["robot_id"]: r for r in api.get_json("/v1/robots")["robots"]}  # api -> ingest
        assert robots["r1"]["counts"]["accepted"] == len(scans)
        assert api.get_json("/healthz")["mapper_lag"] == 0  # api -> mappers/*/q/health and ingest
        for path in ("/v1/maps/lab/grid?format=npy", "/v1/robots/r1/local-grid?format=npy"):  # maps/, robots/*/q
            status, _, body = api.get_bytes(path)
            assert status == 200, (path, body[:300])
    finally:
        for p in reversed(started):
            p.stop()

