"""Links carry protocol messages between a host and a thimble: Zenoh, serial or CAN.

All three implement :class:`pi_thimble.links.base.Link`; :func:`open_link` picks one from a URL.
The transport libraries (zenoh, pyserial, python-can) are imported only by the link that uses
them, when it is opened.
"""

from __future__ import annotations

from typing import Any

from pi_thimble.errors import ConfigError
from pi_thimble.links.base import Link, LinkStats, Received, Role
from pi_thimble.links.can_link import CanLink
from pi_thimble.links.serial_link import SerialLink
from pi_thimble.links.zenoh_link import ZenohLink
from pi_thimble.zenoh_config import make_config

URL_FORMS = (
    "zenoh",
    "zenoh:<endpoint> (connect to it, e.g. zenoh:tcp/127.0.0.1:7447)",
    "serial://<port> or serial:<port> (e.g. serial:///dev/ttyUSB0, serial:/dev/pts/3)",
    "loop:// | socket://<host>:<port> | rfc2217://... (pyserial URLs)",
    "can://<interface>/<channel> (e.g. can://socketcan/can0, can://virtual/test)",
)
_PYSERIAL_SCHEMES = ("loop://", "socket://", "rfc2217://", "spy://", "alt://", "hwgrep://")


def open_link(url: str, role: Role, device_id: int, **kw: Any) -> Link:
    """Open the link named by ``url`` for ``role`` and ``device_id``.

    Keyword arguments go to the link class: zenoh takes ``session`` or ``config``, ``prefix``,
    ``info_provider``, ``on_message``; serial ``baud``, ...; CAN ``bitrate``, ... .
    """
    if not isinstance(url, str):
        raise ConfigError("link", url, "; ".join(URL_FORMS))
    if url == "zenoh" or url.startswith("zenoh:"):
        target = kw.pop("session", None) or kw.pop("config", None)
        endpoint = url[len("zenoh:"):].lstrip("/") if url.startswith("zenoh:") else ""
        if target is None:
            target = make_config(connect=[endpoint] if endpoint else ())
        elif endpoint:
            raise ConfigError("link", url, "an endpoint in the URL or a session/config, not both")
        return ZenohLink(target, role=role, device_id=device_id, **kw)
    if url.startswith("serial:"):
        port = url[len("serial://"):] if url.startswith("serial://") else url[len("serial:"):]
        if not port:
            raise ConfigError("link", url, "; ".join(URL_FORMS))
        return SerialLink(port, role=role, device_id=device_id, **kw)
    if url.startswith(_PYSERIAL_SCHEMES) or url.startswith("/dev/"):
        return SerialLink(url, role=role, device_id=device_id, **kw)
    if url.startswith("can://"):
        interface, _, channel = url[len("can://"):].partition("/")
        if not interface or not channel:
            raise ConfigError("link", url, "can://<interface>/<channel>")
        return CanLink(channel, role=role, device_id=device_id, interface=interface, **kw)
    raise ConfigError("link", url, "; ".join(URL_FORMS))


__all__ = ["Link", "LinkStats", "Received", "Role", "URL_FORMS", "open_link"]
