"""`thimble-host bridge` and duplicate / mismatched ids: it warns when the device's frames carry
another id than --device-id (nothing is forwarded), and refuses to forward commands while a
live service already has its id."""

from __future__ import annotations

import subprocess
import time

from pi_thimble.links.serial_link import SerialLink
from pi_thimble.links.zenoh_link import ZenohLink
from pi_thimble.protocol import Command
from pi_thimble.rig_guard import IdGuard

from host.bridge.bridge import Bridge
from host.bridge.discovery import ThimbleDirectory


def test_bridge_warns_when_the_device_id_does_not_match(null_modem, fake_thimble, prefix,
                                                        endpoint, processes, stop_process,
                                                        thimble_host_argv, tmp_path) -> None:
    fake_thimble(lambda on_msg, info: SerialLink(null_modem.path_a, "device", 24,
                                                 on_message=on_msg, info_provider=info),
                 24, rate_hz=100.0)
    err_path = tmp_path / "bridge.err"
    with open(err_path, "w") as err_file:
        proc = subprocess.Popen(
            thimble_host_argv("bridge", f"serial://{null_modem.path_b}", "--device-id", "25",
                              "--prefix", prefix, "--listen", endpoint),
            stdout=subprocess.DEVNULL, stderr=err_file, text=True)
    processes.append(proc)
    # the warning comes once the bridge has seen wrong-id frames for 2 s: wait for it
    deadline = time.monotonic() + 30.0
    while "WARNING: forwarding nothing" not in err_path.read_text():
        assert proc.poll() is None and time.monotonic() < deadline, err_path.read_text()
        time.sleep(0.05)
    assert stop_process(proc) == 0
    err = err_path.read_text()
    assert "WARNING: forwarding nothing" in err and "--device-id 25" in err, err
    assert "0 states" in err


def test_bridge_refuses_commands_while_its_id_clashes(null_modem, fake_thimble, prefix,
                                                      zenoh_pair, wait_until) -> None:
    """A bridged thimble 26 while a live service (its owner token) also claims 26."""
    class Svc:
        clash = None

    dev = fake_thimble(lambda on_msg, info: SerialLink(null_modem.path_a, "device", 26,
                                                       on_message=on_msg, info_provider=info),
                       26, rate_hz=100.0)
    s1, s2 = zenoh_pair
    other = ZenohLink(s2, prefix, "device", 26)
    guard = IdGuard.attach(other, Svc())
    assert guard is not None
    try:
        with Bridge(f"serial://{null_modem.path_b}", s1, prefix, 26) as bridge, \
                ThimbleDirectory(s1, prefix, fetch_info=False) as directory:
            assert wait_until(lambda: bridge.clash is not None, 10.0), bridge.stats()
            assert wait_until(lambda: (e := directory.get(26)) is not None and e.clash, 10.0)
            assert "2 services claim this id" in directory.get(26).clash_text()
            host = ZenohLink(s1, prefix, "host", 26)
            try:
                n0 = len(dev.commands)
                for seq in range(20):
                    host.send(Command(device_id=26, seq=seq + 1, t_host=time.monotonic(),
                                      alpha=0.0, beta=0.0, d=0.001, ttl=1.0,
                                      epoch=host.epoch))
                    time.sleep(0.01)
                time.sleep(0.3)
                assert len(dev.commands) == n0  # none forwarded
            finally:
                host.close()
    finally:
        guard.close()
        other.close()


def test_find_clashes_names_the_id_claimed_twice(zenoh_pair, prefix) -> None:
    """What `thimble-host run` asks before a session: ids claimed by two live services."""
    from host.bridge.discovery import find_clashes

    class Svc:
        clash = None

    s1, s2 = zenoh_pair
    links = [ZenohLink(s1, prefix, "device", 27), ZenohLink(s2, prefix, "device", 27),
             ZenohLink(s2, prefix, "device", 28)]
    guards = [IdGuard.attach(lk, Svc()) for lk in links]
    try:
        clash = find_clashes(s1, prefix, [27, 28], timeout=5.0)
        assert [e.device_id for e in clash] == [27] and len(clash[0].owners) == 2
        assert "thimble 27: 2 services claim this id" in clash[0].clash_text()
    finally:
        for g in guards:
            assert g is not None
            g.close()
        for lk in links:
            lk.close()
