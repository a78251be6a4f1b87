"""What every way of running the device service needs before its loop starts: the links
opened in the device role and attached, and the thimble's calibration loaded. Used by
``pi-thimble run`` (one thimble or a rig), its benchmarks, and the multi-thimble service."""

from __future__ import annotations

import argparse
import json
import logging
from collections.abc import Callable
from types import FrameType
from typing import TYPE_CHECKING, Any

from pi_thimble import zenoh_config
from pi_thimble.config import CanLinkConfig, Config, SerialLinkConfig, ZenohLinkConfig
from pi_thimble.errors import ThimbleError
from pi_thimble.links.base import Link
from pi_thimble.links.can_link import CanLink
from pi_thimble.links.serial_link import SerialLink
from pi_thimble.links.zenoh_link import ZenohLink
from pi_thimble.sdnotify import Notifier

if TYPE_CHECKING:
    import zenoh

    from pi_thimble.device import DeviceService
    from pi_thimble.fsr import FsrCalibration

log = logging.getLogger(__name__)

__all__ = ["zenoh_section", "load_calibration", "open_links"]


def zenoh_section(link: ZenohLinkConfig) -> dict[str, Any]:
    return {"mode": link.mode, "connect": list(link.connect), "listen": list(link.listen),
            "multicast_scouting": link.multicast_scouting}


def load_calibration(cfg: Config, *, quiet: bool = False) -> FsrCalibration | None:
    """The calibration file if there is one (None: nominal); ConfigError if it is broken."""
    from pi_thimble import fsr  # numpy: deferred (the CLI imports this module; --help stays light)

    p = cfg.calibration_path
    if not p.exists():
        if not quiet:
            log.warning("no calibration at %s: using the nominal FSR 400 curve "
                        "(run `pi-thimble calibrate`)", p)
        return None
    cal = fsr.load_calibration(p)
    if (cal.r_m_ohm, cal.v_supply) != (cfg.fsr.r_m_ohm, cfg.fsr.v_supply) and not quiet:
        log.warning("calibration %s was fitted with R_M = %g Ω, V+ = %g V but the config says "
                    "%g Ω, %g V: the calibration's divider is used", p, cal.r_m_ohm,
                    cal.v_supply, cfg.fsr.r_m_ohm, cfg.fsr.v_supply)
    return cal


def open_links(cfg: Config, args: argparse.Namespace | None,
               service: DeviceService) -> list[Link]:
    """Open every configured link in the device role and attach it to ``service``.

    Zenoh command-line flags (``--mode/--connect/--listen``) override the first Zenoh link.
    """
    links: list[Link] = []
    first_zenoh = True
    try:
        for lc in cfg.links:
            link: Link
            if isinstance(lc, ZenohLinkConfig):
                section = {**zenoh_section(lc),  # + mutual TLS and the device's ACL
                           **zenoh_config.device_section(lc, cfg.device.id)}
                zc = zenoh_config.config_from(args if first_zenoh else None, section)
                first_zenoh = False
                link = ZenohLink(zc, prefix=lc.prefix, role="device", device_id=cfg.device.id)
                log.info("zenoh link: %s under %s/thimble/%d", _endpoints_of(zc), lc.prefix,
                         cfg.device.id)
            elif isinstance(lc, SerialLinkConfig):
                link = SerialLink(lc.url, role="device", device_id=cfg.device.id, baud=lc.baud)
            else:
                assert isinstance(lc, CanLinkConfig)
                link = CanLink(lc.channel, role="device", device_id=cfg.device.id,
                               interface=lc.interface, bitrate=lc.bitrate)
            service.attach(link)
            links.append(link)
    except BaseException:
        for link in links:
            link.close()
        raise
    return links


def _endpoints_of(zc: zenoh.Config) -> str:
    """'listening on [...], connecting to [...]' of a zenoh.Config (for the start-up log)."""
    def get(key: str) -> object:
        try:
            return json.loads(zc.get_json(key))
        except Exception:  # noqa: BLE001 - only for a log line
            return "?"

    return f"listening on {get('listen/endpoints')}, connecting to {get('connect/endpoints')}"


class StoppingNotice:
    """``notice(reason)``: tell systemd once that the service is stopping (``STOPPING=1`` with
    the reason); later calls and a missing or disabled notifier do nothing."""

    def __init__(self, notifier: Notifier | None) -> None:
        self.notifier = notifier
        self.sent = False

    def __call__(self, reason: str) -> None:
        n = self.notifier
        if n is not None and n.enabled and not self.sent:
            self.sent = True
            n.stopping(f"stopping: {reason}")


def install_stop_signals(request_stop: Callable[[], None],
                         notice: Callable[[str], None]) -> None:
    """SIGTERM and SIGINT stop the service: logged, systemd told, ``request_stop()`` (the
    handler only sets a flag: it never runs inside the loop's own locks)."""
    import signal

    def _stop(signum: int, _frame: FrameType | None) -> None:
        name = signal.Signals(signum).name
        log.info("signal %s: stopping", name)
        notice(name)
        request_stop()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)


def run_loop_thread(run: Callable[[], object]) -> None:
    """Run the device loop on its own thread (so that signals reach this one) and wait for it;
    a loop that crashed is logged and raised as ThimbleError after the loop's own clean-up."""
    import threading

    crashed: list[BaseException] = []

    def loop() -> None:
        try:
            run()
        except BaseException as exc:  # noqa: BLE001 - reported below; caller's finally releases
            crashed.append(exc)

    worker = threading.Thread(target=loop, name="pi-thimble-loop")
    worker.start()
    while worker.is_alive():
        worker.join(0.2)
    if crashed:
        log.critical("device loop crashed: %r (servos released)", crashed[0])
        raise ThimbleError(f"device loop crashed: {crashed[0]!r}") from crashed[0]
