"""ThimbleDirectory on real Zenoh peers, and `thimble-host devices --json` as a subprocess."""

from __future__ import annotations

import json
import subprocess

import zenoh
from pi_thimble.links.zenoh_link import ZenohLink
from pi_thimble.protocol import Mode
from pi_thimble.zenoh_config import make_config

from host.bridge.discovery import ThimbleDirectory, parse_key, thimble_key, via_key


def test_keys() -> None:
    assert thimble_key("rtt", 3, "state") == "rtt/thimble/3/state"
    assert via_key("lab/a", 3, "can") == "lab/a/thimble/3/alive/via/can"
    assert parse_key("lab/a", "lab/a/thimble/12/alive/via/serial") == (
        12, ("alive", "via", "serial"))
    assert parse_key("rtt", "rtt/thimble/x/state") is None
    assert parse_key("rtt", "other/thimble/1/state") is None


def test_native_thimble_is_discovered(zenoh_pair, fake_thimble, prefix) -> None:
    dev_session, host_session = zenoh_pair
    changes: list[int] = []
    with ThimbleDirectory(host_session, prefix, on_change=changes.append) as directory:
        dev = fake_thimble(
            lambda on_msg, info: ZenohLink(dev_session, prefix, "device", 5, on_message=on_msg,
                                           info_provider=info),
            5, rate_hz=100.0, skip=5)
        entry = directory.wait_device(5, timeout=10.0)
        assert entry is not None, directory.entries()
        assert directory.wait_for(lambda es: es[0].received >= 40, timeout=10.0)
        entry = directory.get(5)
        assert entry is not None and entry.alive and entry.link == "zenoh" and not entry.bridged
        assert entry.info is not None and entry.name == "index"
        assert entry.info.firmware_version == "0.1.0-test" and entry.info.protocol_version == 1
        assert entry.state is not None and entry.state.mode == Mode.SAFE
        assert entry.age is not None and 0.0 <= entry.age < 1.0
        assert 0.1 < entry.loss_rate < 0.6  # every 5th state never sent: 20 %
        assert entry.appearances == 1 and 5 in changes
        d = entry.to_dict()
        assert d["mode"] == "SAFE" and d["firmware_version"] == "0.1.0-test"
        json.dumps(d)  # JSON-friendly

        # bad samples on the state key are counted, never raised
        host_session.put(thimble_key(prefix, 5, "state"), b"\x00garbage")
        assert directory.wait_for(lambda es: es[0].bad_frames == 1, timeout=5.0)

        # the token goes with the device; the directory keeps what it saw
        dev.close()
        assert directory.wait_for(lambda es: not es[0].alive, timeout=10.0)
        entry = directory.get(5)
        assert entry is not None and entry.info is not None and entry.received >= 40


def test_history_reports_thimbles_already_up(zenoh_pair, fake_thimble, prefix) -> None:
    dev_session, host_session = zenoh_pair
    for i in (1, 2):
        fake_thimble(lambda on_msg, info, i=i: ZenohLink(
            dev_session, prefix, "device", i, on_message=on_msg, info_provider=info), i)
    # wait until the devices are surely up before the directory opens
    with ThimbleDirectory(host_session, prefix, fetch_info=False) as probe:
        assert probe.wait_for(lambda es: len([e for e in es if e.alive]) == 2, 10.0)
    with ThimbleDirectory(host_session, prefix) as directory:
        assert directory.wait_for(
            lambda es: [e.device_id for e in es if e.alive and e.info is not None] == [1, 2],
            timeout=10.0), directory.entries()


def test_devices_cli_json(fake_thimble, prefix, endpoint, processes, thimble_host_argv) -> None:
    """`thimble-host devices --json` in its own process sees a device on a loopback peer."""
    with zenoh.open(make_config(listen=(endpoint,))) as session:
        fake_thimble(lambda on_msg, info: ZenohLink(session, prefix, "device", 9,
                                                    on_message=on_msg, info_provider=info),
                     9, rate_hz=100.0)
        proc = subprocess.Popen(
            thimble_host_argv("devices", "--json", "--seconds", "1.5", "--prefix", prefix,
                              "--connect", endpoint),
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        processes.append(proc)
        out, err = proc.communicate(timeout=60.0)
    assert proc.returncode == 0, err
    rows = json.loads(out)
    assert [r["id"] for r in rows] == [9], rows
    row = rows[0]
    assert row["alive"] and row["link"] == "zenoh" and not row["bridged"]
    assert row["name"] == "index" and row["firmware_version"] == "0.1.0-test"
    assert row["protocol_version"] == 1 and row["mode"] == "SAFE"
    assert row["received"] > 10 and row["age_s"] is not None and row["age_s"] < 1.0
    assert 0.0 <= row["loss_rate"] < 0.5  # none sent are withheld; a loaded machine drops some


def test_devices_cli_table_when_nothing_is_there(prefix, endpoint, processes,
                                                 thimble_host_argv) -> None:
    proc = subprocess.Popen(
        thimble_host_argv("devices", "--seconds", "0.3", "--prefix", prefix, "--listen",
                          endpoint),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    processes.append(proc)
    out, err = proc.communicate(timeout=60.0)
    assert proc.returncode == 0, err
    assert out == "" and "no thimbles seen" in err


def test_devices_table_layout() -> None:
    from host.cli.devices import table

    rows = [
        {"id": 1, "name": "thumb", "alive": True, "mode": "ACTIVE", "firmware_version": "0.1.0",
         "protocol_version": 1, "link": "serial", "bridged": True, "age_s": 0.0123,
         "received": 200, "loss_rate": 0.015},
        {"id": 12, "name": None, "alive": False, "mode": None, "firmware_version": None,
         "protocol_version": None, "link": "zenoh", "bridged": False, "age_s": None,
         "received": 0, "loss_rate": 0.0},
    ]
    lines = table(rows).splitlines()
    assert lines[0].split()[:3] == ["id", "name", "alive"]
    assert "serial (bridged)" in lines[1] and "0.012" in lines[1] and "1.5 %" in lines[1]
    assert lines[2].split()[:4] == ["12", "-", "no", "-"]
