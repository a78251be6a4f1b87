"""Mutual TLS and access control for the Zenoh sessions: pure builders of Zenoh config parts.

Facts this relies on (eclipse-zenoh 1.10.2, checked on loopback with two processes; details
and figures in docs/security.md):

- ``tls/<host>:<port>`` endpoints with ``transport/link/tls`` keys ``root_ca_certificate``,
  ``listen_certificate``, ``listen_private_key``, ``connect_certificate``,
  ``connect_private_key``, ``enable_mtls``, ``verify_name_on_connect``,
  ``close_link_on_expiration``. With ``enable_mtls`` a listener refuses a peer without a
  certificate, with a certificate of another CA, or with an expired certificate (the session
  never opens). With ``verify_name_on_connect`` the connecting side also refuses a server whose
  certificate has no subjectAltName for the endpoint's host (IP or DNS name).
- ``access_control`` {enabled, default_permission, rules [{id, messages, flows, permission,
  key_exprs}], subjects [{id, cert_common_names, ...}], policies [{rules, subjects}]}: a
  subject with only an id matches every peer; ``cert_common_names`` match the peer
  certificate's CN exactly (no wildcards). The rules filter messages on the faces of the
  session that carries the config: ingress (from the peer) and egress (to the peer).

Identities (host.ops.pki): ``pt-host`` (the host), ``pt-thimble-<device>`` (a thimble),
``pt-router-<name>`` (a router).
"""

from __future__ import annotations

import ipaddress
import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pi_thimble.errors import ConfigError

log = logging.getLogger(__name__)

SECURITY_MODES: tuple[str, ...] = ("mtls", "none")
#: CN of the host's certificate (host.ops.pki.HOST_CN)
HOST_CN = "pt-host"
DEVICE_CN_PREFIX = "pt-thimble-"
ROUTER_CN_PREFIX = "pt-router-"
#: where `thimble-host deploy --credentials` installs a thimble's files on the Pi
PI_TLS_DIR = "/etc/pi-thimble/tls"
#: protocols whose links are authenticated and encrypted by TLS
TLS_PROTOCOLS: tuple[str, ...] = ("tls", "quic")
#: Zenoh ACL message kinds other than data publications (declarations, queries, liveliness)
CONTROL_MESSAGES: tuple[str, ...] = (
    "declare_subscriber", "declare_queryable", "query", "reply",
    "liveliness_token", "liveliness_query", "declare_liveliness_subscriber",
)
DATA_MESSAGES: tuple[str, ...] = ("put", "delete")

_warned: set[tuple[str, ...]] = set()


@dataclass(frozen=True)
class TlsFiles:
    """One identity's PEM files and whether the connecting side checks the server's name."""

    ca: str  #: the project CA's certificate (trust anchor)
    cert: str  #: this identity's certificate
    key: str  #: this identity's private key (PKCS#8 PEM, file mode 0600)
    verify_name: bool = True  #: check the server certificate's SAN against the endpoint host

    @classmethod
    def in_dir(cls, d: str | Path, verify_name: bool = True) -> TlsFiles:
        """``<d>/ca.pem``, ``<d>/cert.pem``, ``<d>/key.pem`` (the deploy/pki layout)."""
        d = Path(d)
        return cls(str(d / "ca.pem"), str(d / "cert.pem"), str(d / "key.pem"), verify_name)

    def check(self, field: str) -> None:
        """ConfigError naming the first missing file; a key readable by others is warned."""
        for name in ("ca", "cert", "key"):
            p = Path(getattr(self, name))
            if not p.is_file():
                raise ConfigError(f"{field}.{name}", str(p), "an existing PEM file")
        mode = Path(self.key).stat().st_mode & 0o777
        if mode & 0o077:
            log.warning("TLS private key %s has mode %o: readable by others (allowed: 0600)",
                        self.key, mode)


def endpoint_host(endpoint: str) -> str:
    """``tcp/192.168.1.5:7447`` → ``192.168.1.5``; ``tls/[::1]:7447`` → ``::1``."""
    addr = endpoint.partition("/")[2].split("#", 1)[0]
    if addr.startswith("["):
        return addr[1:].partition("]")[0]
    return addr.rpartition(":")[0] if ":" in addr else addr


def is_loopback(endpoint: str) -> bool:
    """Whether an endpoint's address is a loopback address (or ``localhost``)."""
    proto = endpoint.partition("/")[0]
    if proto in ("unixsock-stream", "unixpipe"):
        return True
    host = endpoint_host(endpoint)
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def plain_endpoints(endpoints: Iterable[str]) -> list[str]:
    """The endpoints whose links are not TLS (tcp, udp, ws, ...)."""
    return [e for e in endpoints if e.partition("/")[0] not in TLS_PROTOCOLS]


def unauthenticated_exposure(endpoints: Iterable[str], tls: bool) -> list[str]:
    """The endpoints on which a session would talk to anyone without authentication: every
    non-loopback endpoint when TLS is off, the non-loopback plain ones when it is on."""
    eps = list(endpoints)
    return [e for e in (eps if not tls else plain_endpoints(eps)) if not is_loopback(e)]


def warn_unauthenticated(endpoints: Sequence[str], where: str) -> bool:
    """Log the loud WARNING (once per process and endpoint set) for endpoints that run
    without authentication off loopback; returns whether there were any."""
    if not endpoints:
        return False
    key = (where, *sorted(endpoints))
    if key not in _warned:
        _warned.add(key)
        log.warning(
            "SECURITY: %s runs WITHOUT AUTHENTICATION on %s: anyone on this network can "
            "command the thimble (press the finger up to the force cap), read its state and "
            "flood it. Use mutual TLS (docs/security.md: `thimble-host keys`, security = "
            "\"mtls\", tls/ endpoints) unless this network is trusted.",
            where, ", ".join(endpoints))
    return True


def tls_json(files: TlsFiles) -> dict[str, Any]:
    """The ``transport/link/tls`` object: the same identity listens and connects, mutual
    authentication on, links closed when the peer's certificate expires."""
    return {
        "root_ca_certificate": files.ca,
        "listen_certificate": files.cert,
        "listen_private_key": files.key,
        "connect_certificate": files.cert,
        "connect_private_key": files.key,
        "enable_mtls": True,
        "verify_name_on_connect": bool(files.verify_name),
        "close_link_on_expiration": True,
    }


def _check_cns(field: str, cns: Sequence[str]) -> list[str]:
    out = []
    for cn in cns:
        if not isinstance(cn, str) or not cn or any(c in cn for c in "\"\n"):
            raise ConfigError(field, cn, "certificate common names like 'pt-host'")
        out.append(cn)
    return out


def _any_peer_rules() -> list[dict[str, Any]]:
    """What every authenticated peer may do: declarations, replies and liveliness both ways,
    queries out of this session, and receive this session's own puts. Queries *into* the
    session are not in it: each list grants them to its commanders only."""
    return [
        {"id": "control", "messages": [m for m in CONTROL_MESSAGES if m != "query"],
         "flows": ["ingress", "egress"], "permission": "allow", "key_exprs": ["**"]},
        {"id": "query-out", "messages": ["query"], "flows": ["egress"], "permission": "allow",
         "key_exprs": ["**"]},
        {"id": "data-out", "messages": list(DATA_MESSAGES), "flows": ["egress"],
         "permission": "allow", "key_exprs": ["**"]},
    ]


def device_acl(prefix: str, device_id: int, command_from: Sequence[str]) -> dict[str, Any]:
    """The device session's ``access_control``: default deny; only peers whose certificate
    CN is in ``command_from`` (the host, or the router the host goes through) may put on
    ``<prefix>/thimble/<id>/cmd`` and query ``<prefix>/thimble/<id>/info``; no peer may put
    or delete anything else into the device, nor query anything else; declarations, replies
    and liveliness pass; the device's own publications (state) go out to every authenticated
    peer."""
    cns = _check_cns("acl.command_from", command_from)
    if not cns:
        raise ConfigError("acl.command_from", [], "at least one host certificate CN")
    rules = [*_any_peer_rules(),
             {"id": "cmd-in", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
              "key_exprs": [f"{prefix}/thimble/{device_id}/cmd"]},
             {"id": "info-query-in", "messages": ["query"], "flows": ["ingress"],
              "permission": "allow", "key_exprs": [f"{prefix}/thimble/{device_id}/info"]}]
    return {
        "enabled": True, "default_permission": "deny", "rules": rules,
        "subjects": [{"id": "any-peer"}, {"id": "commanders", "cert_common_names": cns}],
        "policies": [{"id": "peers", "rules": ["control", "query-out", "data-out"],
                      "subjects": ["any-peer"]},
                     {"id": "command", "rules": ["cmd-in", "info-query-in"],
                      "subjects": ["commanders"]}],
    }


def host_acl(prefix: str, host_cns: Sequence[str], device_cns: Sequence[str]
             ) -> dict[str, Any]:
    """The host's (or a router's) ``access_control``: default deny; peers with a host CN
    may put anything (commands, operator samples, bridged states) and query anything (a
    thimble's info); peers with a device CN may put only on ``<prefix>/thimble/*/state`` and
    query nothing; declarations, replies and liveliness pass. With no device CN known, states
    are accepted from every authenticated peer (warned); queries still only from host CNs."""
    hosts = _check_cns("acl.command_from", host_cns) or [HOST_CN]
    devices = _check_cns("acl.state_from", device_cns)
    rules = [*_any_peer_rules(),
             {"id": "host-in", "messages": [*DATA_MESSAGES, "query"], "flows": ["ingress"],
              "permission": "allow", "key_exprs": ["**"]},
             {"id": "state-in", "messages": ["put"], "flows": ["ingress"],
              "permission": "allow", "key_exprs": [f"{prefix}/thimble/*/state"]}]
    subjects: list[dict[str, Any]] = [{"id": "any-peer"},
                                      {"id": "hosts", "cert_common_names": hosts}]
    policies = [{"id": "peers", "rules": ["control", "query-out", "data-out"],
                 "subjects": ["any-peer"]},
                {"id": "hosts", "rules": ["host-in"], "subjects": ["hosts"]}]
    if devices:
        subjects.append({"id": "devices", "cert_common_names": devices})
        policies.append({"id": "states", "rules": ["state-in"], "subjects": ["devices"]})
    else:
        log.warning("access control: no thimble certificate CN known (give --device-cn or a "
                    "keys directory with devices/): states are accepted from every peer "
                    "certified by the CA")
        policies.append({"id": "states", "rules": ["state-in"], "subjects": ["any-peer"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def _keys_root_of(ident: Path) -> Path | None:
    """The keys root an identity folder sits in (``<root>/host``, ``<root>/hosts/<n>``,
    ``<root>/devices/<n>``, ``<root>/routers/<n>``), when it has the CA folder."""
    if ident.name == "host":
        cand = ident.parent
    elif ident.parent.name in ("hosts", "devices", "routers"):
        cand = ident.parent.parent
    else:
        return None
    return cand if (cand / "ca" / "ca.pem").is_file() else None


def _subdirs(d: Path) -> list[str]:
    return sorted(x.name for x in d.iterdir() if x.is_dir()) if d.is_dir() else []


def keys_dir_identity(root: str | Path) -> tuple[Path, list[str], list[str]]:
    """For a keys directory (host.ops.pki layout) or an identity folder: the identity's
    folder, the CNs allowed to command (host role: to put anything), and the thimble CNs
    allowed to publish state.

    A keys root (with ``host/`` or ``ca/``) gives ``<root>/host``; an identity folder (with
    ``cert.pem``, e.g. ``<root>/routers/lab`` or the Pi's /etc/pi-thimble/tls) gives itself.
    The CN lists come from the keys root's folders (``pt-host``, ``pt-host-<hosts/*>``,
    ``pt-router-<routers/*>``; ``pt-thimble-<devices/*>``), empty when there is no keys root.
    """
    root = Path(root).expanduser()
    if (root / "cert.pem").is_file():
        ident, keys_root = root, _keys_root_of(root)
    else:
        ident, keys_root = root / "host", root
    if keys_root is None:
        return ident, [], []
    hosts = [HOST_CN] + [f"{HOST_CN}-{h}" for h in _subdirs(keys_root / "hosts")] \
        + [ROUTER_CN_PREFIX + r for r in _subdirs(keys_root / "routers")]
    return ident, hosts, [DEVICE_CN_PREFIX + d for d in _subdirs(keys_root / "devices")]


__all__ = [
    "CONTROL_MESSAGES", "DATA_MESSAGES", "DEVICE_CN_PREFIX", "HOST_CN", "PI_TLS_DIR",
    "ROUTER_CN_PREFIX", "SECURITY_MODES", "TLS_PROTOCOLS", "TlsFiles", "device_acl",
    "endpoint_host", "host_acl", "is_loopback", "keys_dir_identity", "plain_endpoints",
    "tls_json", "unauthenticated_exposure", "warn_unauthenticated",
]
