"""A Zenoh router: a session in router mode that forwards between hosts and thimbles.

For networks where the host and the thimbles cannot reach each other directly (docs/architecture.md:
peer-to-peer by default, a router when the network needs one). Host and devices then
connect to the router's endpoint (client or peer mode with ``connect`` endpoints); Zenoh
retries a lost endpoint every 100..500 ms (:data:`pi_thimble.zenoh_config.RECONNECT_RETRY`),
so a router that is restarted on the same endpoint is found again without restarting them.

The config comes from :func:`pi_thimble.zenoh_config.config_from` (the shared Zenoh flags and
``[zenoh]`` TOML section, so transport options such as TLS apply here too), with the mode
forced to ``router`` and multicast scouting off unless asked for explicitly.
"""

from __future__ import annotations

import argparse
import logging
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from pi_thimble.errors import ConfigError
from pi_thimble.zenoh_config import config_from

from host.errors import BridgeError

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

#: where the router listens when no endpoint is given (loopback: nothing is exposed by default;
#: the device service's default is 7447 on the same address, so the router takes the next one)
DEFAULT_LISTEN: tuple[str, ...] = ("tcp/127.0.0.1:7448",)


class RouterError(BridgeError, RuntimeError):
    """The router could not be configured or opened (names the field and what is allowed)."""


@dataclass(frozen=True)
class RouterStatus:
    """What the router sees now."""

    zid: str  #: the router's Zenoh id
    listen: tuple[str, ...]  #: configured listen endpoints
    sessions: int  #: open transports (connected clients, peers, routers)


def router_config(args: argparse.Namespace | None,
                  section: Mapping[str, Any] | None = None
                  ) -> tuple[zenoh.Config, tuple[str, ...]]:
    """The router's ``zenoh.Config`` and its listen endpoints.

    ``args`` carries the shared Zenoh flags (``--mode``, ``--connect``, ``--listen``,
    ``--zenoh-config``, ``--multicast-scouting``); ``--mode`` may only be ``router``. Without
    ``--listen`` (and no listen endpoints in ``section`` or the config file) the router listens
    on :data:`DEFAULT_LISTEN`. Raises RouterError.
    """
    import json

    mode = getattr(args, "mode", None) if args is not None else None
    sec = dict(section or {})
    if mode not in (None, "router") or sec.get("mode", "router") != "router":
        raise RouterError(f"zenoh mode {mode or sec.get('mode')!r} is not allowed for a "
                          "router; allowed: router")
    ns = argparse.Namespace(**vars(args)) if args is not None else argparse.Namespace()
    ns.mode = "router"
    has_file = bool(getattr(ns, "zenoh_config", None) or sec.get("config_file"))
    if not getattr(ns, "listen", None) and not sec.get("listen") and not has_file:
        ns.listen = list(DEFAULT_LISTEN)
    try:
        conf = config_from(ns, sec)
        listen = conf.get_json("listen/endpoints")
    except ConfigError as exc:
        raise RouterError(str(exc)) from exc
    eps = json.loads(listen) if isinstance(listen, str) else listen
    if isinstance(eps, Mapping):  # per-mode form of a config file
        eps = eps.get("router", [])
    return conf, tuple(str(e) for e in eps or ())


class Router:
    """A running Zenoh router session (a context manager; ``close()`` is idempotent)."""

    def __init__(self, config: zenoh.Config, listen: tuple[str, ...] = ()) -> None:
        import zenoh

        try:
            self._session = zenoh.open(config)
        except zenoh.ZError as exc:
            raise RouterError(f"zenoh router on {list(listen)} could not open: {exc}") from exc
        self.listen = tuple(listen)
        self._closed = False
        self._lock = threading.Lock()
        log.info("zenoh router %s listening on %s", self._session.info.zid(), list(listen))

    def status(self) -> RouterStatus:
        """Id, endpoints and the number of open sessions."""
        info = self._session.info
        try:
            n = len(list(info.transports()))
        except Exception:  # noqa: BLE001 - a diagnostic only
            n = -1
        return RouterStatus(str(info.zid()), self.listen, n)

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._session.close()

    def __enter__(self) -> Router:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = ["DEFAULT_LISTEN", "Router", "RouterError", "RouterStatus", "router_config"]
