"""The x86 side of `make pi-check` (scripts/pi_check.sh): write the arm64 service's
two-thimble config, then discover both thimbles on 127.0.0.1, command them and check their
States (ACTIVE, pressing) across the two architectures."""

from __future__ import annotations

import argparse
import sys
import threading
import time

PREFIX = "picheck"
IDS = (1, 2)


def config_text(port: int) -> str:
    thimbles = "".join(f"""
[[thimbles]]
calibration_path = "/opt/pi-check/calibration-{i}.json"
[thimbles.device]
id = {i}
name = "{name}"
[thimbles.hardware.adc]
channel = {i - 1}
[thimbles.hardware.servos]
channels = {[4 * (i - 1), 4 * (i - 1) + 1, 4 * (i - 1) + 2]}
""" for i, name in zip(IDS, ("thumb", "index"), strict=True))
    return f"""
[rates]
loop_hz = 100.0
[[links]]
type = "zenoh"
listen = ["tcp/127.0.0.1:{port}"]
prefix = "{PREFIX}"
[hardware]
backend = "emulated"
""" + thimbles


def check(port: int, pid: int | None, timeout: float) -> int:
    import zenoh
    from pi_thimble.links.zenoh_link import ZenohLink
    from pi_thimble.protocol import Command, Mode, State
    from pi_thimble.zenoh_config import make_config

    from host.bridge.discovery import ThimbleDirectory

    def alive() -> bool:
        if pid is None:
            return True
        try:
            import os

            os.kill(pid, 0)
            return True
        except OSError:
            return False

    t0 = time.monotonic()
    conf = make_config(mode="peer", connect=[f"tcp/127.0.0.1:{port}"])
    with zenoh.open(conf) as session, ThimbleDirectory(session, PREFIX) as directory:
        ok = False
        while time.monotonic() - t0 < timeout and alive():
            if directory.wait_for(lambda es: all(any(e.device_id == i and e.alive and e.info
                                                     and e.state for e in es) for i in IDS),
                                  1.0):
                ok = True
                break
        if not ok:
            print(f"pi-check: both thimbles not discovered within {timeout} s "
                  f"(service alive: {alive()})", file=sys.stderr)
            return 1
        for e in directory.entries():
            print(f"discovered thimble {e.device_id} ({e.info.name}): firmware "
                  f"{e.info.firmware_version}, mode {e.state.mode.name}, after "
                  f"{time.monotonic() - t0:.1f} s")
        states: dict[int, list[State]] = {i: [] for i in IDS}
        lock = threading.Lock()

        def on(msg: object) -> None:
            if isinstance(msg, State):
                with lock:
                    states[msg.device_id].append(msg)

        links = [ZenohLink(session, PREFIX, "host", i, on_message=on) for i in IDS]
        try:
            seq = 0
            t_cmd = time.monotonic()
            while time.monotonic() - t_cmd < 4.0:
                seq += 1
                for i, link in zip(IDS, links, strict=True):
                    link.send(Command(device_id=i, seq=seq, t_host=time.monotonic(),
                                      alpha=0.0, beta=0.0, d=0.001 * i, ttl=0.5,
                                      epoch=link.epoch))
                time.sleep(0.01)
        finally:
            for link in links:
                link.close()
        bad = 0
        for i in IDS:
            with lock:
                got = list(states[i])
            active = [s for s in got if s.mode == Mode.ACTIVE and abs(s.d - 0.001 * i) < 1e-6]
            print(f"thimble {i}: {len(got)} States in 4 s of commands, {len(active)} ACTIVE at "
                  f"d = {i} mm" + (f", force {active[-1].force:.2f} N" if active else ""))
            if not active:
                bad += 1
        print(f"pi-check host: {'OK' if not bad else 'FAILED'} after "
              f"{time.monotonic() - t0:.1f} s")
        return 1 if bad else 0


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--pid", type=int, default=None)
    p.add_argument("--write-config", default=None)
    p.add_argument("--timeout", type=float, default=180.0)
    a = p.parse_args()
    if a.write_config:
        with open(a.write_config, "w", encoding="utf-8") as f:
            f.write(config_text(a.port))
        return 0
    return check(a.port, a.pid, a.timeout)


if __name__ == "__main__":
    sys.exit(main())
