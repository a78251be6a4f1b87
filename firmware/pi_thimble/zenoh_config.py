"""The one place a ``zenoh.Config`` is built: TOML section, then command-line overrides.

Defaults are explicit: peer mode, no endpoints unless given, and multicast scouting OFF (a
peer only talks to the endpoints it is told about) unless a caller enables it explicitly.
The TOML section (for example ``[zenoh]`` of the device config) may hold::

    mode = "peer"                       # "peer" | "client" | "router"
    connect = ["tcp/192.168.1.10:7447"] # endpoints to connect to
    listen = ["tcp/0.0.0.0:7447"]       # endpoints to listen on
    multicast_scouting = false          # true only on a lab network that wants it
    config_file = "zenoh.json5"         # optional: a full Zenoh JSON5 config as the base
    [zenoh.extra]                       # optional: raw Zenoh config keys, JSON values
    "transport/unicast/max_links" = 2

Command-line flags (``--mode``, ``--connect``, ``--listen``, ``--zenoh-config``,
``--multicast-scouting``) override the TOML values.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterable, Mapping
from typing import Any

from pi_thimble.errors import ConfigError

MODES: tuple[str, ...] = ("peer", "client", "router")
_PROTOCOLS = ("tcp", "udp", "tls", "quic", "unixsock-stream", "ws", "serial", "unixpipe")
#: how often a lost connect endpoint is tried again [ms]: Zenoh's own default backs off to 4 s,
#: which would keep a restarted thimble or router unreachable for up to 4 s (issue 7: feedback
#: back within 2 s of a device's restart, data again within 5 s of a router's)
RECONNECT_RETRY: dict[str, float] = {"period_init_ms": 100, "period_max_ms": 500,
                                     "period_increase_factor": 2}


def _endpoints(field: str, values: Iterable[str] | str | None) -> list[str]:
    if values is None:
        return []
    if isinstance(values, str):
        values = [values]
    out = []
    for v in values:
        proto, sep, addr = str(v).partition("/")
        if not isinstance(v, str) or not sep or not addr or proto not in _PROTOCOLS:
            raise ConfigError(field, v, f"'<protocol>/<address>' with protocol in {_PROTOCOLS}")
        out.append(v)
    return out


def make_config(
    mode: str | None = "peer",
    connect: Iterable[str] = (),
    listen: Iterable[str] = (),
    multicast_scouting: bool = False,
    extra: Mapping[str, Any] | None = None,
    base: Any = None,
) -> Any:
    """A ``zenoh.Config`` with explicit mode and endpoints and multicast scouting as given.

    extra: raw Zenoh config keys (e.g. "transport/unicast/max_links") to JSON-serialisable
    values, applied last; base: a ``zenoh.Config`` to start from (e.g. read from a file): its
    mode and endpoints are kept unless ``mode`` / ``connect`` / ``listen`` are given, while
    multicast scouting is always set from ``multicast_scouting``.
    """
    import zenoh

    if mode is None and base is None:
        mode = "peer"
    if mode is not None and mode not in MODES:
        raise ConfigError("zenoh.mode", mode, f"one of {MODES}")
    conn = _endpoints("zenoh.connect", connect)
    lis = _endpoints("zenoh.listen", listen)
    if mode == "client" and not conn and base is None:
        raise ConfigError("zenoh.connect", conn, "at least one endpoint in client mode")
    conf = base if base is not None else zenoh.Config()
    try:
        if mode is not None:
            conf.insert_json5("mode", json.dumps(mode))
        if conn or base is None:
            conf.insert_json5("connect/endpoints", json.dumps(conn))
        if lis or base is None:
            conf.insert_json5("listen/endpoints", json.dumps(lis))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
        if base is None:
            conf.insert_json5("connect/retry", json.dumps(RECONNECT_RETRY))
        for key, value in (extra or {}).items():
            conf.insert_json5(str(key), json.dumps(value))
    except zenoh.ZError as e:
        raise ConfigError("zenoh", str(e), "valid Zenoh configuration keys and values") from e
    return conf


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """Add --mode, --connect, --listen, --zenoh-config and --multicast-scouting to ``parser``."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--mode", choices=MODES, default=None, help="Zenoh session mode")
    g.add_argument(
        "--connect", action="append", default=None, metavar="ENDPOINT",
        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    g.add_argument(
        "--listen", action="append", default=None, metavar="ENDPOINT",
        help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    g.add_argument(
        "--zenoh-config", default=None, metavar="FILE", help="a Zenoh JSON5 config file as the base"
    )
    g.add_argument(
        "--multicast-scouting", action="store_true", default=None,
        help="enable Zenoh multicast scouting (off by default)",
    )


def config_from(args: argparse.Namespace | None, toml_section: Mapping[str, Any] | None) -> Any:
    """Build the ``zenoh.Config`` from a TOML section with the command-line flags on top."""
    import zenoh

    sec = dict(toml_section or {})
    known = {"mode", "connect", "listen", "multicast_scouting", "config_file", "extra"}
    unknown = set(sec) - known
    if unknown:
        raise ConfigError(f"zenoh.{sorted(unknown)[0]}", sec[sorted(unknown)[0]], f"keys {known}")

    def pick(flag: str, key: str, default: Any) -> Any:
        v = getattr(args, flag, None) if args is not None else None
        return v if v is not None else sec.get(key, default)

    path = pick("zenoh_config", "config_file", None)
    base = None
    if path:
        try:
            base = zenoh.Config.from_file(str(path))
        except (zenoh.ZError, OSError) as e:
            raise ConfigError("zenoh.config_file", path, f"a readable Zenoh config ({e})") from e
    extra = sec.get("extra") or {}
    if not isinstance(extra, Mapping):
        raise ConfigError("zenoh.extra", extra, "a table of Zenoh config keys")
    scouting = pick("multicast_scouting", "multicast_scouting", False)
    if not isinstance(scouting, bool):
        raise ConfigError("zenoh.multicast_scouting", scouting, "true or false")
    return make_config(
        mode=pick("mode", "mode", None if base is not None else "peer"),
        connect=pick("connect", "connect", ()),
        listen=pick("listen", "listen", ()),
        multicast_scouting=scouting,
        extra=extra,
        base=base,
    )


__all__ = ["MODES", "add_zenoh_arguments", "config_from", "make_config"]
