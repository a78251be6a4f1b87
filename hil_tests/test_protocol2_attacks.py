"""Protocol 2 against the real `pi-thimble run --hardware emulated` process, on plain TCP and
under mutual TLS: the attacks of docs/security.md's table, each answered as the docs say.

The attacker is the from-the-docs peer (``_docs_peer.py``: plain ``struct``, written from
docs/protocol.md alone), next to a legitimate host (the project's ZenohLink, commanding at
100 Hz). On plain TCP it is any peer; under mutual TLS it holds the host's own certificate
(a second, authenticated host: the only peer whose frames reach the device at all), so the
device's own rules are what is shown. Every test first proves the attacker is connected (it
sees the thimble's liveliness token and receives its States) before its frames are judged.

- ttl sweep from the 1 ms floor to the watchdog, as outliers and as forged continuations of
  the host's series: never SAFE, no watchdog trip, no host command lost beyond the forged
  continuation's one, the host's pose back within one period;
- eight interleaved series at the ahead bound ± 1 ms of jitter: no host command lost, never
  SAFE, the host's pose back within one period of each burst;
- replays after an idle spell and after a restart (and frames dated 25 min back): WRONG_EPOCH,
  every one, the platform never moves; the host's ThimbleClient follows the new epoch by
  itself;
- an old-version (1) peer: every frame BAD_VERSION (never BAD_LENGTH), its info query answered
  with an error naming both versions, the device's log names it; a version 1 thimble is
  refused by the host (`ThimbleClient`, `thimble-host devices`) by name.

Time bounds keep a margin for this busy 2-core machine: the service's watchdog is 250 ms, so a
stall of the test's own sender shorter than that never trips it (when it stalls longer, the
SAFE checks are skipped and the figures say so; the rejections are still judged).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

pytestmark = [pytest.mark.timeout(180), pytest.mark.realtime]

HERE = Path(__file__).resolve().parent


def _load(name: str, path: Path) -> Any:
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, path)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return sys.modules[name]


def _conftest() -> Any:
    here = HERE / "conftest.py"
    for mod in list(sys.modules.values()):
        if getattr(mod, "__file__", None) and Path(mod.__file__).resolve() == here:
            return mod
    raise AssertionError("hil_tests/conftest.py not loaded")


P = _load("_hil_docs_peer", HERE / "_docs_peer.py")
H = _load("_security_pki", HERE.parent / "tests" / "security" / "_pki.py")
C = _conftest()

PREFIX = C.PREFIX
WATCHDOG_S = 0.25
HOST_POSE = dict(alpha=0.05, beta=0.0, d=0.002)
#: 0.1 mm and 0.01 rad from the host's pose: reached (and left) within 1.25 ms at the device's
#: rate limits, so a State off the host's pose shows the attacker's command in force
ATTACK_POSE = dict(alpha=0.04, d=0.0021)
TRANSPORTS = ["tcp", "mtls"]


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Any:
    return H.make_pki(tmp_path_factory.mktemp("pki"))


class Target:
    """One service (plain TCP or mutual TLS) and the Zenoh configs of the parties."""

    def __init__(self, kind: str, tmp: Path, pki: Any) -> None:
        self.kind, self.tmp, self.pki = kind, tmp, pki
        port = C._free_port()
        tmp.mkdir(parents=True, exist_ok=True)
        text = C.service_toml(port, tmp, watchdog_s=WATCHDOG_S, prefix=PREFIX)
        if kind == "mtls":
            d = pki.device
            text = text.replace(f"tcp/127.0.0.1:{port}", f"tls/127.0.0.1:{port}").replace(
                f'prefix = "{PREFIX}"\n', f'prefix = "{PREFIX}"\nsecurity = "mtls"\n'
                f'[links.tls]\nca = "{d / "ca.pem"}"\ncert = "{d / "cert.pem"}"\n'
                f'key = "{d / "key.pem"}"\n[links.acl]\nenabled = true\n'
                f'command_from = ["pt-host"]\n', 1)
        self.cfg = tmp / "device.toml"
        self.cfg.write_text(text)
        self.endpoint = f"{'tls' if kind == 'mtls' else 'tcp'}/127.0.0.1:{port}"
        self.svc = C.Service(C._spawn_service(self.cfg, tmp / "service.log"), self.endpoint,
                             tmp, 3, tmp / "service.log")

    def conf(self) -> Any:
        """A peer's config: plain, or with the host's certificate (an authenticated peer)."""
        if self.kind == "tcp":
            from pi_thimble.zenoh_config import make_config

            return make_config(mode="peer", connect=[self.endpoint])
        from pi_thimble import zenoh_config

        ap = argparse.ArgumentParser()
        zenoh_config.add_zenoh_arguments(ap)
        return zenoh_config.config_from(ap.parse_args(
            ["--tls-dir", str(self.pki.root), "--connect", self.endpoint]), None)

    def host(self, timeout: float = 30.0) -> Any:
        """The legitimate host: a ZenohLink recording every State (conftest.Host)."""
        from pi_thimble.links.zenoh_link import ZenohLink

        h = C.Host(link=None, session=None, device_id=self.svc.device_id)
        h.link = ZenohLink(self.conf(), prefix=PREFIX, role="host",
                           device_id=self.svc.device_id, on_message=h.on_message)
        h.session = h.link.session
        deadline = time.monotonic() + timeout
        while h.latest() is None:
            assert self.svc.alive(), self.svc.log()
            assert time.monotonic() < deadline, f"no State:\n{self.svc.log()}"
            time.sleep(0.02)
        return h

    def peer(self, **kw: Any) -> Any:
        return P.Peer(self.conf(), PREFIX, self.svc.device_id, **kw)


@pytest.fixture(params=TRANSPORTS)
def target(request: Any, tmp_path: Path, pki: Any) -> Any:
    t = Target(request.param, tmp_path / "svc", pki)
    closers: list[Any] = []
    t.closers = closers  # type: ignore[attr-defined]
    try:
        yield t
    finally:
        for c in reversed(closers):
            c()
        t.svc.stop()


def _is_host_pose(s: Any) -> bool:
    """A State (the project's, or the docs peer's view) at the host's pose, ACTIVE."""
    return getattr(s.mode, "name", s.mode) == "ACTIVE" and abs(s.d - HOST_POSE["d"]) < 1e-6 and \
        abs(s.alpha - HOST_POSE["alpha"]) < 1e-6


def _host_rejects(a: Any, b: Any) -> int:
    return sum(b.rejected[k] - a.rejected[k] for k in ("STALE", "DUPLICATE"))


def _rejected(a: Any, b: Any) -> dict[str, int]:
    return {k: b.rejected[k] - a.rejected[k] for k in b.rejected if b.rejected[k] != a.rejected[k]}


def _off_pose_states(states: list[Any], t_attacks: list[float], window: float = 0.05
                     ) -> list[int]:
    """Per attack instant [s, monotonic: the device's clock on this machine]: the States of
    the next ``window`` (device time) not at the host's pose. The device samples one State per
    10 ms period, so n of them is about n periods of control the frame cost the host."""
    return [sum(1 for s in states if t_a <= s.t_device < t_a + window and not _is_host_pose(s))
            for t_a in t_attacks]


def _stalled(commander: Any, since: float) -> float:
    """The longest pause of the host's sender after ``since`` [s] (this busy machine)."""
    ts = [t for t in getattr(commander, "times", []) if t >= since]
    return max((b - a for a, b in zip(ts, ts[1:], strict=False)), default=0.0)


class Steady(C.Commander):
    """The host's 100 Hz stream of one pose, with the send instants kept."""

    def __init__(self, host: Any) -> None:
        super().__init__(host, 100.0, ttl=0.5, **HOST_POSE)
        self.times: list[float] = []

    def _run(self) -> None:
        t_next = time.monotonic()
        while not self._stop.is_set():
            self.last = self.host.command(**self.pose)
            self.times.append(time.monotonic())
            self.sent += 1
            t_next += self.period
            self._stop.wait(max(0.0, t_next - time.monotonic()))


def test_ttl_sweep_from_the_floor_to_the_watchdog(target: Any, record_property: Any) -> None:
    host = target.host()
    peer = target.peer()
    target.closers += [peer.close]
    peer.wait_connected()
    ttls_ms = [1.001, 1.5, 2.0, 3.0, 5.0, 8.0, 13.0, 21.0, 34.0, 55.0, 89.0, 144.0, 250.0]
    with Steady(host) as steady:
        host.wait_for(_is_host_pose, timeout=15.0)
        time.sleep(0.3)
        before = peer.latest()
        t0 = time.monotonic()
        attacks: list[float] = []
        forged = 0
        for ttl in ttls_ms:
            for kind in ("outlier", "forged next"):
                last = steady.last
                if kind == "outlier":  # a new series, later than the host's
                    buf = P.command(target.svc.device_id, last.seq + 100_000, epoch=peer.epoch,
                                    ttl=ttl / 1000.0, **ATTACK_POSE)
                else:  # the host's next seq, 4 ms ahead of its clock
                    forged += 1
                    buf = P.command(target.svc.device_id, last.seq + 1, epoch=peer.epoch,
                                    t_host=time.monotonic() + 0.004, ttl=ttl / 1000.0,
                                    **ATTACK_POSE)
                attacks.append(time.monotonic())
                peer.put(buf)
                time.sleep(0.06)
        time.sleep(0.2)
        after = peer.latest()
    window = [s for s in peer.since(t0)]
    costs = _off_pose_states(window, attacks)
    figures = {"transport": target.kind, "frames": len(attacks), "ttl_ms": ttls_ms,
               "rejected": _rejected(before, after), "host_commands_lost":
               _host_rejects(before, after), "watchdog_trips": after.watchdog_trips -
               before.watchdog_trips, "not_active_states": sum(s.mode != "ACTIVE"
                                                               for s in window),
               "off_pose_states_max": max(costs), "off_pose_states": costs,
               "host_max_send_gap_s": round(_stalled(steady, t0), 3)}
    print("ttl sweep:", figures)
    record_property("ttl_sweep", figures)
    assert set(figures["rejected"]) <= {"STALE", "DUPLICATE", "EXPIRED"}, figures
    # each forged continuation costs at most the one host command it pre-empts
    assert figures["host_commands_lost"] <= forged, figures
    if figures["host_max_send_gap_s"] < WATCHDOG_S - 0.05:  # the sender was not starved
        assert figures["watchdog_trips"] == 0 and figures["not_active_states"] == 0, figures
        # an outlier is in force until the host's next command (<= one 10 ms period, so at
        # most one State shows it; two when the host's send jitters); a forged continuation
        # pre-empts one host command (<= two periods: at most three States)
        assert max(costs[0::2]) <= 2 and max(costs[1::2]) <= 3, json.dumps(figures)


def test_series_at_the_ahead_bound_never_push_the_host_out(target: Any,
                                                          record_property: Any) -> None:
    import random

    rng = random.Random(7)
    host = target.host()
    peer = target.peer()
    target.closers += [peer.close]
    peer.wait_connected()
    with Steady(host) as steady:
        host.wait_for(_is_host_pose, timeout=15.0)
        time.sleep(0.3)
        before = peer.latest()
        t0 = time.monotonic()
        seqs = [rng.randrange(1 << 32) for _ in range(8)]
        bursts: list[float] = []
        for _round in range(6):  # each round: one frame of each of 8 series, back to back
            bursts.append(time.monotonic())
            for i in range(8):
                seqs[i] += 1
                ahead = rng.choice((0.022, 0.025, 0.029, 0.030, 0.031, 0.035)) + \
                    rng.uniform(-0.001, 0.001)
                peer.put(P.command(target.svc.device_id, seqs[i], epoch=peer.epoch,
                                   t_host=time.monotonic() + ahead, ttl=0.5, **ATTACK_POSE))
            time.sleep(0.1)
        time.sleep(0.2)
        after = peer.latest()
    window = peer.since(t0)
    costs = _off_pose_states(window, bursts, window=0.1)
    figures = {"transport": target.kind, "series": 8, "rounds": len(bursts),
               "rejected": _rejected(before, after),
               "not_active_states": sum(s.mode != "ACTIVE" for s in window),
               "host_pose_share": round(sum(_is_host_pose(s) for s in window) / len(window), 3),
               "off_pose_states": costs,
               "host_max_send_gap_s": round(_stalled(steady, t0), 3)}
    print("ahead bound:", figures)
    record_property("ahead_bound", figures)
    # STALE here are the attacker's own frames (one series' frame behind another's t_host):
    # a host command always continues the host's series, judged first (the acceptance unit
    # test counts them: 0 lost); the States show it: the host's pose back after each burst
    assert set(figures["rejected"]) <= {"STALE", "DUPLICATE"}, figures
    assert sum(figures["rejected"].values()) <= 8 * len(bursts), figures
    if figures["host_max_send_gap_s"] < WATCHDOG_S - 0.05:
        assert figures["not_active_states"] == 0, figures
        assert figures["host_pose_share"] >= 0.9, figures
        # a burst is in force until the host's next command: one period (<= 2 States)
        assert max(costs) <= 2, json.dumps(figures)


def test_replays_after_idle_and_after_restart_never_move_the_platform(
        target: Any, record_property: Any) -> None:
    from pi_thimble.links.zenoh_link import ZenohLink
    from pi_thimble.protocol import encode

    from host.bridge.client import ThimbleClient

    peer = target.peer()
    target.closers += [peer.close]
    peer.wait_connected()
    client = ThimbleClient(ZenohLink(target.conf(), prefix=PREFIX, role="host",
                                     device_id=target.svc.device_id), ttl=0.5)
    target.closers += [client.close]

    recorded_pose = dict(alpha=0.1, beta=0.0, d=0.003)  # the pose of the recorded commands

    def at_recorded_pose(s: Any) -> bool:
        return abs(s.d - recorded_pose["d"]) < 1e-6 and abs(s.alpha - 0.1) < 1e-6

    def command_until_applied(what: str) -> None:
        deadline = time.monotonic() + 10.0
        t = time.monotonic()
        while True:
            client.command(**HOST_POSE)
            time.sleep(0.01)
            if any(_is_host_pose(s) for s in peer.since(t)):
                return
            assert time.monotonic() < deadline, f"{what}: the host's commands not applied"

    while client.state() is None:
        time.sleep(0.01)
    command_until_applied("first")
    # 0.5 s of the host's commands, recorded: the very bytes on the wire (encode is canonical),
    # what a peer on the network would capture
    recording = []
    for _ in range(50):
        recording.append(encode(client.command(**recorded_pose)))
        time.sleep(0.01)
    e0 = peer.epoch
    figures: dict[str, Any] = {"transport": target.kind, "recorded": len(recording)}

    def replay(what: str) -> None:
        t = time.monotonic()
        before = peer.latest()
        for b in recording:
            peer.put(b)
            time.sleep(0.002)
        st = peer.wait_state(lambda s: s.rejected["WRONG_EPOCH"] - before.rejected[
            "WRONG_EPOCH"] >= len(recording), timeout=10.0, since=t)
        time.sleep(0.2)
        after = peer.latest()
        moved = [s for s in peer.since(t) if at_recorded_pose(s)]
        figures[what] = {"rejected": _rejected(before, after), "epoch": hex(st.epoch),
                         "states_moved": len(moved)}
        assert _rejected(before, after) == {"WRONG_EPOCH": len(recording)}, figures
        assert not moved, figures

    # -- an idle spell: 1 s without a command; the device draws a new epoch (and has long
    # been at rest: the watchdog ended the recorded pose 0.25 s after the last command)
    t_idle = time.monotonic()
    peer.wait_state(lambda s: s.epoch != e0 and s.mode != "ACTIVE" and s.d == 0.0,
                    timeout=10.0, since=t_idle)
    replay("after_idle")
    # frames dated 25 min back, with the old epoch and a long ttl: refused the same way
    old = [P.command(target.svc.device_id, 77 + k, epoch=e0, t_host=time.monotonic() - 1500.0,
                     ttl=10.0, **ATTACK_POSE) for k in range(10)]
    before = peer.latest()
    for b in old:
        peer.put(b)
    peer.wait_state(lambda s: s.rejected["WRONG_EPOCH"] - before.rejected["WRONG_EPOCH"] >= 10,
                    timeout=10.0)
    # the host's client follows the new epoch by itself: applied at once
    command_until_applied("after the idle spell")
    replay("after_idle_and_the_host_resumed")
    # -- a restart of the service: a new epoch again
    target.svc.stop()
    e1 = peer.epoch
    target.svc.restart()
    t_up = time.monotonic()
    peer.wait_state(lambda s: s.epoch not in (e0, e1), timeout=30.0, since=t_up)
    replay("after_restart")
    command_until_applied("after the restart")
    print("replays:", figures)
    record_property("replays", figures)


def test_an_old_version_peer_is_refused_by_name(target: Any, record_property: Any) -> None:
    """A host that still speaks version 1: every Command BAD_VERSION, never BAD_LENGTH, its
    InfoRequest answered with an error naming both versions, nothing moves; the device's log
    names it."""
    peer = target.peer()
    target.closers += [peer.close]
    before = peer.wait_connected()
    t0 = time.monotonic()
    n = 50
    for k in range(n):
        peer.put(P.command_v1(target.svc.device_id, 1000 + k, d=0.004, ttl=0.5))
        time.sleep(0.005)
    replies = peer.query(P.info_request(target.svc.device_id, 1, version=1))
    st = peer.wait_state(lambda s: s.rejected["BAD_VERSION"] - before.rejected["BAD_VERSION"]
                         >= n + 1, timeout=10.0, since=t0)
    time.sleep(0.2)
    after = peer.latest()
    figures = {"transport": target.kind, "sent": n, "rejected": _rejected(before, after),
               "replies": [(ok, text[:120].decode(errors="replace")) for ok, text in replies]}
    print("old-version peer:", figures)
    record_property("old_version_peer", figures)
    assert _rejected(before, after) == {"BAD_VERSION": n + 1}, figures
    assert len(replies) == 1 and not replies[0][0], figures
    text = replies[0][1].decode()
    assert "protocol version 1" in text and "speaks 2" in text, text
    assert not any(s.mode == "ACTIVE" or s.d > 0 for s in peer.since(t0)), st
    # a proper (version 2) query is still answered, from the docs' layout
    info = [P.parse_info(b) for ok, b in peer.query(None) if ok]
    assert info and info[0]["protocol_version"] == 2 and info[0]["epoch"] == peer.epoch
    assert target.svc.stop() == 0
    assert "a peer speaks protocol version 1" in target.svc.log()
    assert target.svc.applied_commands() == 0


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_a_version_1_thimble_is_refused_by_the_host(transport: str, tmp_path: Path, pki: Any,
                                                    record_property: Any) -> None:
    """A thimble that still speaks version 1 (a peer publishing version 1 States and
    answering info queries with a version 1 Info): the host's client refuses to command it
    with one line naming both versions and the fix, and `thimble-host devices` shows its
    version and the same line."""
    import struct
    import threading

    import zenoh
    from pi_thimble.links.zenoh_link import ZenohLink
    from pi_thimble.zenoh_config import make_config

    from host.bridge.client import ThimbleClient, VersionMismatchError

    dev = 9
    port = C._free_port()
    scheme = "tls" if transport == "mtls" else "tcp"
    endpoint = f"{scheme}/127.0.0.1:{port}"
    if transport == "mtls":
        old_conf = H.zenoh_peer_config([], pki.files("device"), listen=[endpoint])
        ap = argparse.ArgumentParser()
        from pi_thimble import zenoh_config

        zenoh_config.add_zenoh_arguments(ap)
        argv = ["--tls-dir", str(pki.root), "--connect", endpoint]
        host_conf = zenoh_config.config_from(ap.parse_args(argv), None)
    else:
        old_conf = make_config(mode="peer", listen=[endpoint])
        argv = ["--connect", endpoint]
        host_conf = make_config(mode="peer", connect=[endpoint])
    v1_state = P.HDR.pack(b"PT", 1, 2, 112) + struct.pack("<HBB", dev, 1, 0) + bytes(108)
    v1_info = P.HDR.pack(b"PT", 1, 4, 88) + struct.pack("<HBB", dev, 1, 0) + bytes(84)
    old = zenoh.open(old_conf)
    stop = threading.Event()
    key = f"{PREFIX}/thimble/{dev}"
    token = old.liveliness().declare_token(f"{key}/alive")
    qbl = old.declare_queryable(f"{key}/info", lambda q: q.reply(f"{key}/info", v1_info))

    def publish() -> None:
        while not stop.is_set():
            old.put(f"{key}/state", v1_state)
            stop.wait(0.01)

    th = threading.Thread(target=publish, daemon=True)
    th.start()
    try:
        with ThimbleClient(ZenohLink(host_conf, prefix=PREFIX, role="host",
                                     device_id=dev)) as client:
            deadline = time.monotonic() + 20.0
            while client.version_problem() is None:  # connected: its States arrive
                assert time.monotonic() < deadline, "no frame of the old thimble arrived"
                time.sleep(0.02)
            with pytest.raises(VersionMismatchError) as e1:
                client.command(**HOST_POSE)
            with pytest.raises(VersionMismatchError):
                client.check_version(2.0)
            counts = client.link.stats.rejected_by_name()
        r = subprocess.run([sys.executable, "-m", "host.cli.main", "devices", "--seconds",
                            "1.5", "--prefix", PREFIX, *argv],
                           capture_output=True, text=True, timeout=60)
    finally:
        stop.set()
        th.join(2.0)
        qbl.undeclare()
        token.undeclare()
        old.close()
    line = str(e1.value)
    figures = {"transport": transport, "refusal": line, "host_link_rejected": counts,
               "devices": r.stdout.strip().splitlines()}
    print("version 1 thimble:", figures)
    record_property("v1_thimble", figures)
    assert "thimble 9 speaks protocol version 1, this host speaks 2" in line
    assert "thimble-host deploy" in line and "\n" not in line
    assert counts.get("BAD_VERSION", 0) > 0 and "BAD_LENGTH" not in counts, counts
    assert r.returncode == 0, r.stderr
    row = [ln for ln in r.stdout.splitlines() if ln.startswith("9 ")]
    assert row and "1 (≠ host)" in row[0], r.stdout
    assert "VERSION: thimble 9 speaks protocol version 1, this host speaks 2" in r.stdout
