"""ZenohLink between two processes on tcp/127.0.0.1 with multicast scouting off; zenoh_config."""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import zenoh
from pi_thimble.errors import ConfigError
from pi_thimble.links import open_link
from pi_thimble.links.zenoh_link import ZenohLink, thimble_key
from pi_thimble.protocol import (
    Command,
    Info,
    Mode,
    ModeReason,
    Reject,
    State,
    encode,
)
from pi_thimble.zenoh_config import add_zenoh_arguments, config_from, make_config

_spec = importlib.util.spec_from_file_location("_net", Path(__file__).with_name("_net.py"))
_net = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_net)
free_port, wait_until = _net.free_port, _net.wait_until

DEV = 21

# The device side, in its own process: publishes State at 100 Hz echoing the newest command's
# seq in adc_raw, answers info queries, holds the liveliness token; stops when stdin closes.
CHILD = textwrap.dedent(
    """
    import sys, threading, time
    from pi_thimble.links.zenoh_link import ZenohLink
    from pi_thimble.protocol import Calibration, Command, Info, Limits, Mode, ModeReason, State
    from pi_thimble.zenoh_config import make_config

    endpoint, prefix, dev = sys.argv[1], sys.argv[2], int(sys.argv[3])
    info = Info(dev, "child", "9.9.9", 1, Calibration(2.5, 1.0, 0.2, 1e4, 3.3),
                Limits(0.5, 0.004, 8.0, 1000.0, 2000.0), 0x0BADCAFE, 100.0, 0.05)
    last = [-1]
    n = [0]
    def on_msg(m):
        if isinstance(m, Command):
            last[0] = m.seq
            n[0] += 1
    stop = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    link = ZenohLink(make_config(listen=[endpoint]), prefix, "device", dev, on_message=on_msg,
                     info_provider=lambda: info)
    print("READY", flush=True)
    seq = 0
    t_end = time.monotonic() + 120
    while not stop.is_set() and time.monotonic() < t_end:
        seq += 1
        link.send(State(dev, seq, time.monotonic(), 0.5, last[0], 0.0, 0.0, 0.001,
                        (1500.0, 1500.0, 1500.0), Mode.ACTIVE, ModeReason.NONE))
        stop.wait(0.01)
    link.close()
    print("COMMANDS", n[0], flush=True)
    """
)


@pytest.fixture
def device_process():
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    prefix = f"pttest{port}"
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, endpoint, prefix, str(DEV)],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        line = proc.stdout.readline()
        assert line.strip() == "READY", (line, proc.stderr.read() if proc.poll() else "")
        yield proc, endpoint, prefix
    finally:
        if proc.poll() is None:
            try:
                proc.stdin.close()
                proc.wait(timeout=15)
            except (subprocess.TimeoutExpired, OSError):
                proc.kill()
                proc.wait(timeout=5)


def test_zenoh_two_processes(device_process):
    proc, endpoint, prefix = device_process
    conf = make_config(connect=[endpoint])
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    with ZenohLink(conf, prefix, "host", DEV) as host:
        assert host.describe() == "zenoh"
        assert wait_until(lambda: host.alive is True, 20.0), "liveliness token not seen"
        assert wait_until(lambda: host.latest(State) is not None, 20.0), "no state"
        seq = 0

        def echoed() -> bool:
            nonlocal seq
            seq += 1
            host.send(Command(DEV, seq, time.monotonic(), 0.1, 0.0, 0.001, 0.2,
                              epoch=host.epoch))
            time.sleep(0.01)
            st = host.latest(State)
            return st is not None and st.msg.adc_raw >= 1

        assert wait_until(echoed, 20.0, period=0.0), "commands never reached the device"
        info = host.request_info(timeout=10.0)
        assert isinstance(info, Info) and info.name == "child" and info.geometry_hash == 0x0BADCAFE
        s = host.stats
        assert s.received >= 2 and s.bad_frames == 0
        proc.stdin.close()  # the device stops: its token must go away
        assert wait_until(lambda: host.alive is False, 20.0), "token still alive"
        proc.wait(timeout=15)
        n_cmds = int(proc.stdout.read().split()[-1])
        assert n_cmds >= 1


@pytest.fixture
def session():
    s = zenoh.open(make_config())
    try:
        yield s
    finally:
        s.close()


def test_zenoh_in_one_session_counts_bad_payloads(session):
    prefix = "ptlocal"
    with ZenohLink(session, prefix, "device", 3) as dev, ZenohLink(session, prefix, "host", 3):
        key = thimble_key(prefix, 3, "cmd")
        session.put(key, b"garbage")
        session.put(key, encode(Command(4, 1, 0.0, 0.0, 0.0, 0.0, 0.1)))  # wrong device
        session.put(key, encode(State(3, 1, 0.0, 0.0, 0, 0.0, 0.0, 0.0, (0.0, 0.0, 0.0),
                                      Mode.INIT, ModeReason.STARTUP)))  # wrong direction
        for seq in (1, 2, 5):
            session.put(key, encode(Command(3, seq, 0.0, 0.0, 0.0, 0.0, 0.1)))
        assert wait_until(lambda: dev.latest(Command) is not None and
                          dev.latest(Command).msg.seq == 5, 10.0)
        s = dev.stats
        assert s.rejected[Reject.BAD_MAGIC] == 1
        assert s.rejected[Reject.WRONG_DEVICE] == 1 and s.rejected[Reject.BAD_TYPE] == 1
        assert s.seq_gaps == 2 and s.received == 3
    assert not session.is_closed()  # a shared session is not closed by its links


def test_zenoh_info_without_provider_serves_last_sent(session):
    from pi_thimble.protocol import Calibration, Limits

    info = Info(3, "sent", "1", 1, Calibration(1.0, 1.0, 0.1, 1e4, 3.3),
                Limits(0.5, 0.004, 8.0, 1000.0, 2000.0), 1, 100.0, 0.05)
    with ZenohLink(session, "ptinfo", "device", 3) as dev, \
            ZenohLink(session, "ptinfo", "host", 3) as host:
        assert host.request_info(timeout=0.5) is None  # nothing to serve yet
        dev.send(info)
        got = host.request_info(timeout=5.0)
        assert got is not None and got.name == "sent"


def test_open_link_zenoh_with_session(session):
    with open_link("zenoh", "host", 8, session=session, prefix="ptopen") as link:
        assert isinstance(link, ZenohLink) and link.keys["cmd"] == "ptopen/thimble/8/cmd"


# ------------------------------------------------------------------ zenoh_config


def parse(argv, toml=None):
    ap = argparse.ArgumentParser()
    add_zenoh_arguments(ap)
    return config_from(ap.parse_args(argv), toml)


def get(conf, key):
    return json.loads(conf.get_json(key))


def test_config_defaults_are_explicit_and_scouting_off():
    conf = make_config()
    assert get(conf, "mode") == "peer"
    assert get(conf, "scouting/multicast/enabled") is False
    assert get(conf, "connect/endpoints") == [] and get(conf, "listen/endpoints") == []


def test_config_flags_override_toml():
    toml = {"mode": "peer", "connect": ["tcp/127.0.0.1:7000"], "listen": ["tcp/127.0.0.1:7001"],
            "extra": {"transport/unicast/max_links": 2}}
    conf = parse(["--connect", "tcp/127.0.0.1:7447", "--mode", "client"], toml)
    assert get(conf, "mode") == "client"
    assert get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:7001"]
    assert get(conf, "transport/unicast/max_links") == 2
    assert get(conf, "scouting/multicast/enabled") is False
    assert get(parse([], toml), "connect/endpoints") == ["tcp/127.0.0.1:7000"]
    assert get(parse(["--multicast-scouting"]), "scouting/multicast/enabled") is True


def test_config_from_file_keeps_its_endpoints(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{mode: "peer", listen: {endpoints: ["tcp/127.0.0.1:7999"]},'
                 ' scouting: {multicast: {enabled: true}}}')
    conf = parse(["--zenoh-config", str(f)])
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:7999"]
    assert get(conf, "scouting/multicast/enabled") is False  # only the flag/TOML enables it


@pytest.mark.parametrize("toml,field", [
    ({"mode": "broker"}, "zenoh.mode"),
    ({"connect": ["127.0.0.1:7447"]}, "zenoh.connect"),
    ({"mode": "client"}, "zenoh.connect"),
    ({"multicast_scouting": "yes"}, "zenoh.multicast_scouting"),
    ({"listne": []}, "zenoh.listne"),
])
def test_config_errors_name_the_field(toml, field):
    with pytest.raises(ConfigError) as ei:
        config_from(None, toml)
    assert ei.value.field == field


def test_open_session_closes_and_a_failing_close_raises_or_is_handed_over():
    """open_session closes the session on the way out; a close that fails raises, unless
    on_close_error is given (the rig's device service logs it and goes on)."""
    from pi_thimble.zenoh_session import open_session

    class Session:
        def __init__(self, fail: bool) -> None:
            self.fail, self.closed = fail, False

        def close(self) -> None:
            self.closed = True
            if self.fail:
                raise RuntimeError("close failed")

    with open_session(None, settle_s=0.0, opener=lambda _c: Session(False)) as s:
        pass
    assert s.closed
    with pytest.raises(RuntimeError, match="close failed"):
        with open_session(None, settle_s=0.0, opener=lambda _c: Session(True)):
            pass
    seen: list[Exception] = []
    with open_session(None, settle_s=0.0, opener=lambda _c: Session(True),
                      on_close_error=seen.append) as s:
        pass
    assert s.closed and [str(e) for e in seen] == ["close failed"]
