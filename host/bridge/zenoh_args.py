"""The host tools' Zenoh session from their command-line flags, with the device service's
defaults (prefix, endpoints) when none is given. Multicast scouting stays off."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from pi_thimble.config import ZenohLinkConfig
from pi_thimble.zenoh_config import config_from

if TYPE_CHECKING:
    import zenoh

__all__ = ["DEFAULT_PREFIX", "DEVICE_ENDPOINTS", "zenoh_config", "uses_tls"]

#: the key prefix the device service uses by default ([link] prefix of its config)
DEFAULT_PREFIX: str = ZenohLinkConfig().prefix
#: where the device service listens by default; the host connects there unless told otherwise
DEVICE_ENDPOINTS: tuple[str, ...] = ZenohLinkConfig().listen


def zenoh_config(args: argparse.Namespace, *, connect: tuple[str, ...] = (),
                 listen: tuple[str, ...] = ()) -> zenoh.Config:
    """The session config from the Zenoh flags; when none of --connect, --listen and
    --zenoh-config is given, ``connect`` / ``listen`` are used (multicast stays off)."""
    if args.connect is None and args.listen is None and args.zenoh_config is None:
        if uses_tls(args):  # the same default endpoints, over mutual TLS
            connect = tuple(_as_tls(e) for e in connect)
            listen = tuple(_as_tls(e) for e in listen)
        args = argparse.Namespace(**{**vars(args), "connect": list(connect) or None,
                                     "listen": list(listen) or None})
    return config_from(args, None)


def uses_tls(args: argparse.Namespace) -> bool:
    """True when any of the mutual-TLS flags (--tls-dir, --tls-ca/-cert/-key) is given."""
    return any(getattr(args, k, None) for k in ("tls_dir", "tls_ca", "tls_cert", "tls_key"))


def _as_tls(endpoint: str) -> str:
    proto, _, addr = endpoint.partition("/")
    return f"tls/{addr}" if proto == "tcp" else endpoint
