"""`pi-thimble run`: the device service, until SIGTERM/SIGINT (one thimble, or every thimble
of a ``[[thimbles]]`` config in one service)."""

from __future__ import annotations

import argparse
import dataclasses
import logging
from typing import TYPE_CHECKING

from pi_thimble import __version__, zenoh_config
from pi_thimble.cli.common import Subcommands, add_config_arguments, load_config, load_rig
from pi_thimble.config import Config
from pi_thimble.errors import ConfigError
from pi_thimble.hardware import open_hardware
from pi_thimble.links.base import Link
from pi_thimble.protocol import Mode, ModeReason
from pi_thimble.rig import Rig
from pi_thimble.rig_guard import IdGuard
from pi_thimble.sdnotify import Notifier
from pi_thimble.service_setup import (
    StoppingNotice,
    install_stop_signals,
    load_calibration,
    open_links,
    run_loop_thread,
)

if TYPE_CHECKING:
    from pi_thimble.device import DeviceService

log = logging.getLogger(__name__)


def register(sub: Subcommands) -> argparse.ArgumentParser:
    """Add the ``run`` subcommand to the dispatcher's subparsers."""
    sp = sub.add_parser(
        "run", help="run the device service (until SIGTERM/SIGINT)",
        description="Run the device loop: read the FSR, publish State on every link at the "
        "configured rate, apply each valid command as it arrives (through the limits), go SAFE "
        "when commands stop, FAULT on hardware errors (retried). SIGTERM/SIGINT: safe pose "
        "first, then the servos are released and the process exits 0.")
    add_config_arguments(sp)
    sp.add_argument("--device-id", type=int, default=None, metavar="ID",
                    help="override device.id (0..65535): the thimble's id on every link, "
                    "its Zenoh keys and its access-control list")
    zenoh_config.add_zenoh_arguments(sp)
    sp.set_defaults(func=run)
    return sp


def systemd_hooks(service: DeviceService, notifier: Notifier, status: str) -> None:
    """Feed systemd from the device loop: ``service.on_period`` (called on the loop thread at
    the end of every period) sends ``READY=1`` with ``status`` after the first period (links
    attached, the loop runs), then ``WATCHDOG=1`` at most every half watchdog time, and a
    ``STATUS=`` line when the device's mode or its reason changes. A hung loop stops calling
    on_period, the pings stop and systemd restarts the unit (``WatchdogSec`` +
    ``Restart=on-failure``).

    ``notifier``: a :class:`pi_thimble.sdnotify.Notifier` (disabled outside systemd: then no
    hook is installed at all).
    """
    if not notifier.enabled:
        return
    ready = False
    last_mode: tuple[Mode, ModeReason] | None = None

    def on_period(now: float) -> None:
        nonlocal ready, last_mode
        if not ready:
            ready = True
            notifier.ready(status)
        notifier.watchdog(now)
        mode = (service.safety.mode, service.safety.reason)
        if mode != last_mode:
            last_mode = mode
            notifier.status(f"{mode[0].name} ({mode[1].name}); {status}")

    service.on_period = on_period


def run_service(cfg: Config, args: argparse.Namespace | None, *,
                duration: float | None = None, install_signals: bool = True,
                notifier: Notifier | None = None) -> DeviceService:
    """Open hardware and links, run the device loop until a signal (or ``duration``).

    The loop runs on its own thread; the main thread only waits and handles signals, so a
    signal handler never runs inside the loop's own locks. Returns the stopped service.
    ``notifier``: a :class:`pi_thimble.sdnotify.Notifier` to tell systemd about start-up,
    liveness of the loop (watchdog) and shutdown (see :func:`systemd_hooks`); None: none.
    """
    from pi_thimble.device import DeviceService  # numpy: deferred so that --help stays light

    stopping = StoppingNotice(notifier)
    cal = load_calibration(cfg)
    hw = open_hardware(cfg)
    links: list[Link] = []
    guards: list[IdGuard] = []  # duplicate ids (pi_thimble.rig_guard)
    try:
        service = DeviceService(cfg, hw, cal)
        links = open_links(cfg, args, service)
        guards.extend(IdGuard.attach_all(links, service))  # a guard per Zenoh link
        if notifier is not None:
            systemd_hooks(service, notifier,
                          f"device {cfg.device.id} ({cfg.device.name}) at "
                          f"{cfg.rates.loop_hz:g} Hz, hardware {cfg.hardware.backend}")
            if notifier.watchdog_s is not None:
                log.info("systemd watchdog %g s: fed from the device loop every %g s",
                         notifier.watchdog_s, notifier.ping_interval)
        if install_signals:
            install_stop_signals(service.request_stop, stopping)
        log.info("pi-thimble %s: device %d (%s) at %g Hz, hardware %s, links %s",
                 __version__, cfg.device.id, cfg.device.name, cfg.rates.loop_hz,
                 cfg.hardware.backend, ", ".join(link.describe() for link in links))
        run_loop_thread(lambda: service.run(duration=duration))
        return service
    finally:
        stopping("shutdown")
        for g in guards:  # duplicate ids
            g.close()
        for link in links:
            link.close()
        hw.close()


def _run_rig(rig: Rig, args: argparse.Namespace) -> int:
    """One-Pi rig: every thimble of a ``[[thimbles]]`` config in one service."""
    from pi_thimble.multi import run_rig  # numpy: deferred so that --help stays light

    with Notifier.from_environment(unset=True) as notifier:
        multi = run_rig(rig, args, notifier=notifier)
    for s in multi.services:
        st = s.stats()
        log.info("thimble %d stopped after %d periods: %d overruns, %d commands applied, "
                 "%d watchdog trips", s.device_id, st.periods, st.overruns,
                 st.commands_applied, st.watchdog_trips)
    return 0


def run(args: argparse.Namespace) -> int:
    """Serve until a signal; exit 0 after a clean stop."""
    rig = load_rig(args)
    if rig.multi and getattr(args, "thimble", None) is None:
        return _run_rig(rig, args)
    cfg = load_config(args)
    dev_id = getattr(args, "device_id", None)
    if dev_id is not None:
        if not 0 <= dev_id <= 0xFFFF:
            raise ConfigError("--device-id", dev_id, "0..65535")
        cfg = dataclasses.replace(cfg, device=dataclasses.replace(cfg.device, id=dev_id))
    with Notifier.from_environment(unset=True) as notifier:
        service = run_service(cfg, args, notifier=notifier)
    st = service.stats()
    log.info("stopped after %d periods: %d overruns, %d commands applied, %d watchdog trips",
             st.periods, st.overruns, st.commands_applied, st.watchdog_trips)
    return 0
