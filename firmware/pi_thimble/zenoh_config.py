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

    security = "mtls"                   # "mtls" | "none" (see below)
    [zenoh.tls]                         # this identity's PEM files (host.ops.pki layout)
    ca = "/etc/pi-thimble/tls/ca.pem"
    cert = "/etc/pi-thimble/tls/cert.pem"
    key = "/etc/pi-thimble/tls/key.pem"
    verify_name = true                  # check the server certificate's SAN (default true)
    [zenoh.acl]                         # Zenoh access control (pi_thimble.security)
    enabled = true
    role = "device"                     # "device" | "host" ("router" acts as "host")
    prefix = "pt"                       # device role: the key prefix and the device id
    device_id = 1
    command_from = ["pt-host"]          # CNs that may put commands (device) / anything (host)
    state_from = ["pt-thimble-thumb"]   # host role: CNs that may put thimble states

Command-line flags (``--mode``, ``--connect``, ``--listen``, ``--zenoh-config``,
``--multicast-scouting``, ``--tls-dir``, ``--tls-ca``, ``--tls-cert``, ``--tls-key``,
``--tls-no-verify-name``, ``--command-cn``, ``--device-cn``, ``--no-acl``, ``--insecure``)
override the TOML values.

Security (docs/security.md): with TLS files (TOML ``[zenoh.tls]`` or the ``--tls-*`` flags)
the session uses mutual TLS (``enable_mtls``) and every endpoint must be ``tls/`` or
``quic/`` (a plain listener next to it would accept anyone), and the access-control list of
the role is on unless ``acl.enabled = false`` / ``--no-acl``. Without TLS, a non-loopback
endpoint is refused unless plain TCP is asked for explicitly (``security = "none"`` or
``--insecure``), and then a loud WARNING is logged (every start). Loopback endpoints without
TLS stay allowed for development and tests.
"""

from __future__ import annotations

import argparse
import json
import logging
from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING, Any

from pi_thimble import security
from pi_thimble.errors import ConfigError

if TYPE_CHECKING:
    import zenoh

    from pi_thimble.config import ZenohLinkConfig

log = logging.getLogger(__name__)

MODES: tuple[str, ...] = ("peer", "client", "router")
_PROTOCOLS = ("tcp", "udp", "tls", "quic", "unixsock-stream", "ws", "serial", "unixpipe")
#: how often a lost connect endpoint is tried again [ms]: Zenoh's own default backs off to 4 s,
#: which would keep a restarted thimble or router unreachable for up to 4 s (the HIL network tests
#: want feedback back within 2 s of a device's restart, data again within 5 s of a router's)
RECONNECT_RETRY: dict[str, float] = {"period_init_ms": 100, "period_max_ms": 500,
                                     "period_increase_factor": 2}
#: transmit queue length [batches] of the two priorities the thimble streams use (commands
#: REAL_TIME, states DATA_HIGH; Zenoh's default is 2): with congestion control DROP a sender
#: whose transmit task is held off for a few periods on a starved CPU dropped samples
#: (the HIL soak, hil_tests/test_soak.py); 16 express batches bridge 160 ms at 100 Hz, and never
#: block the publisher
TX_QUEUE_SIZE: dict[str, int] = {"real_time": 16, "data_high": 16}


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
    base: zenoh.Config | None = None,
    tls: security.TlsFiles | None = None,
    acl: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """A ``zenoh.Config`` with explicit mode and endpoints and multicast scouting as given.

    extra: raw Zenoh config keys (e.g. "transport/unicast/max_links") to JSON-serialisable
    values, applied last; base: a ``zenoh.Config`` to start from (e.g. read from a file): its
    mode and endpoints are kept unless ``mode`` / ``connect`` / ``listen`` are given, while
    multicast scouting is always set from ``multicast_scouting``. tls: this identity's files
    (mutual TLS, :func:`pi_thimble.security.tls_json`); acl: a Zenoh ``access_control``
    object (:func:`pi_thimble.security.device_acl` / ``host_acl``). The endpoint rules of
    the module docstring are applied by :func:`config_from`, not here.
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
            for prio, n in TX_QUEUE_SIZE.items():
                conf.insert_json5(f"transport/link/tx/queue/size/{prio}", json.dumps(n))
        if tls is not None:
            conf.insert_json5("transport/link/tls", json.dumps(security.tls_json(tls)))
        if acl is not None:
            conf.insert_json5("access_control", json.dumps(dict(acl)))
        for key, value in (extra or {}).items():
            conf.insert_json5(str(key), json.dumps(value))
    except zenoh.ZError as e:
        raise ConfigError("zenoh", str(e), "valid Zenoh configuration keys and values") from e
    return conf


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the Zenoh session flags (endpoints, mode, scouting) and the security flags
    (mutual TLS files, access-control CNs, --insecure) to ``parser``."""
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
    s = parser.add_argument_group("zenoh security (docs/security.md)")
    s.add_argument(
        "--tls-dir", default=None, metavar="DIR",
        help="mutual TLS with the identity in DIR: a keys directory of `thimble-host keys` "
        "(its host/ identity, and the CNs of its devices/ and routers/ for access control) or "
        "one identity's folder with ca.pem, cert.pem, key.pem (e.g. /etc/pi-thimble/tls)",
    )
    s.add_argument("--tls-ca", default=None, metavar="PEM", help="the project CA certificate")
    s.add_argument("--tls-cert", default=None, metavar="PEM", help="this identity's certificate")
    s.add_argument("--tls-key", default=None, metavar="PEM", help="this identity's private key")
    s.add_argument(
        "--tls-no-verify-name", action="store_true", default=None,
        help="do not check the server certificate's subjectAltName against the endpoint's "
        "host (the CA and the access control still apply)",
    )
    s.add_argument(
        "--command-cn", action="append", default=None, metavar="CN",
        help="certificate CN allowed to command (device) / to put anything (host, router); "
        "repeatable; default pt-host (and the keys directory's routers)",
    )
    s.add_argument(
        "--device-cn", action="append", default=None, metavar="CN",
        help="host/router: certificate CN allowed to publish thimble states (repeatable; "
        "default: the keys directory's devices)",
    )
    s.add_argument("--no-acl", action="store_true", default=None,
                   help="mutual TLS without the access-control list")
    s.add_argument(
        "--insecure", action="store_true", default=None,
        help="allow plain (unauthenticated) endpoints off loopback; logs a loud WARNING",
    )


_SECTION_KEYS = {"mode", "connect", "listen", "multicast_scouting", "config_file", "extra",
                 "security", "tls", "acl"}
_TLS_KEYS = {"ca", "cert", "key", "verify_name"}
_ACL_KEYS = {"enabled", "role", "prefix", "device_id", "command_from", "state_from"}
ROLES: tuple[str, ...] = ("device", "host", "router")


def _table(sec: Mapping[str, Any], key: str, known: set[str]) -> dict[str, Any]:
    t = sec.get(key) or {}
    if not isinstance(t, Mapping):
        raise ConfigError(f"zenoh.{key}", t, f"a table with keys {sorted(known)}")
    extra = sorted(set(t) - known)
    if extra:
        raise ConfigError(f"zenoh.{key}.{extra[0]}", t[extra[0]], f"keys {sorted(known)}")
    return dict(t)


def _tls_files(args: argparse.Namespace | None, tls: Mapping[str, Any]
               ) -> tuple[security.TlsFiles | None, list[str], list[str], str]:
    """The TLS files from the flags (first) or the TOML table, the CNs a keys directory
    names (commanders, devices), and the field to blame in errors."""
    a = (lambda k: getattr(args, k, None)) if args is not None else (lambda k: None)
    no_verify = a("tls_no_verify_name")
    verify = tls.get("verify_name", True) if not no_verify else False
    if not isinstance(verify, bool):
        raise ConfigError("zenoh.tls.verify_name", verify, "true or false")
    hosts: list[str] = []
    devices: list[str] = []
    tls_dir = a("tls_dir")
    if tls_dir:
        ident, hosts, devices = security.keys_dir_identity(tls_dir)
        base = security.TlsFiles.in_dir(ident, verify)
        files = security.TlsFiles(a("tls_ca") or base.ca, a("tls_cert") or base.cert,
                                  a("tls_key") or base.key, verify)
        return files, hosts, devices, "--tls-dir"
    flags = [a("tls_ca"), a("tls_cert"), a("tls_key")]
    if any(flags):
        ca, cert, key = flags
        if not (ca and cert and key):
            missing = [n for n, v in zip(("--tls-ca", "--tls-cert", "--tls-key"), flags,
                                         strict=True) if not v][0]
            raise ConfigError(missing, None, "all of --tls-ca, --tls-cert, --tls-key (or "
                              "--tls-dir)")
        return security.TlsFiles(str(ca), str(cert), str(key), verify), hosts, devices, "--tls-ca"
    if any(k in tls for k in ("ca", "cert", "key")):
        vals: list[str] = []
        for k in ("ca", "cert", "key"):
            v = tls.get(k)
            if not isinstance(v, str) or not v:
                raise ConfigError(f"zenoh.tls.{k}", v, "a path to a PEM file")
            vals.append(v)
        return (security.TlsFiles(vals[0], vals[1], vals[2], verify), hosts, devices,
                "zenoh.tls")
    return None, hosts, devices, "zenoh.tls"


def _cn_list(field: str, v: Any) -> list[str]:
    if v is None:
        return []
    if not isinstance(v, list | tuple) or not all(isinstance(x, str) and x for x in v):
        raise ConfigError(field, v, "a list of certificate common names")
    return list(v)


def config_from(args: argparse.Namespace | None,
                toml_section: Mapping[str, Any] | None) -> zenoh.Config:
    """Build the ``zenoh.Config`` from a TOML section with the command-line flags on top,
    applying the security rules of the module docstring."""
    import zenoh

    sec = dict(toml_section or {})
    unknown = set(sec) - _SECTION_KEYS
    if unknown:
        key = sorted(unknown)[0]
        raise ConfigError(f"zenoh.{key}", sec[key], f"keys {sorted(_SECTION_KEYS)}")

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
    mode = pick("mode", "mode", None if base is not None else "peer")
    # a value given as a flag is named as the flag in errors, else as the config field
    def field(flag: str, key: str) -> str:
        given = args is not None and getattr(args, flag, None) is not None
        return f"--{flag.replace('_', '-')}" if given else f"zenoh.{key}"

    connect = _endpoints(field("connect", "connect"), pick("connect", "connect", ()))
    listen = _endpoints(field("listen", "listen"), pick("listen", "listen", ()))

    # -- security
    sec_mode = sec.get("security")
    if sec_mode is not None and sec_mode not in security.SECURITY_MODES:
        raise ConfigError("zenoh.security", sec_mode, " | ".join(security.SECURITY_MODES))
    tls_t = _table(sec, "tls", _TLS_KEYS)
    acl_t = _table(sec, "acl", _ACL_KEYS)
    files, dir_hosts, dir_devices, tls_field = _tls_files(args, tls_t)
    flag_tls = args is not None and any(
        getattr(args, k, None) for k in ("tls_dir", "tls_ca", "tls_cert", "tls_key"))
    if sec_mode == "none" and files is not None and not flag_tls:
        raise ConfigError("zenoh.security", "none", "'mtls' when [tls] files are given (or "
                          "remove the [tls] table)")
    if sec_mode == "mtls" and files is None:
        raise ConfigError("zenoh.tls", None, "ca, cert and key PEM files with security = "
                          "'mtls' (or --tls-dir)")
    insecure = bool(getattr(args, "insecure", None)) or sec_mode == "none"
    acl: dict[str, Any] | None = None
    endpoints = [*connect, *listen]
    if files is not None:
        files.check(tls_field)
        plain = security.plain_endpoints(endpoints)
        if plain:
            raise ConfigError(field("connect", "connect") if plain[0] in connect else
                              field("listen", "listen"), plain[0], "tls/<host>:<port> (or "
                              "quic/) endpoints with mutual TLS: a plain endpoint would let "
                              "anyone in")
        enabled = acl_t.get("enabled", True) and not getattr(args, "no_acl", None)
        if not isinstance(enabled, bool):
            raise ConfigError("zenoh.acl.enabled", enabled, "true or false")
        if enabled:
            acl = _acl(args, acl_t, mode, dir_hosts, dir_devices)
        else:
            log.warning("SECURITY: mutual TLS without access control: every peer certified by "
                        "the CA (any thimble too) may command every thimble")
    else:
        tls_eps = [e for e in endpoints if not security.plain_endpoints([e])]
        if tls_eps:
            raise ConfigError("zenoh.tls", None, f"ca, cert and key PEM files for the TLS "
                              f"endpoint {tls_eps[0]} (--tls-dir or [tls])")
        exposed = security.unauthenticated_exposure(endpoints, tls=False)
        if exposed and not insecure:
            which = field("connect", "connect") if exposed[0] in connect else \
                field("listen", "listen")
            if which.startswith("--"):  # the endpoint came from a flag: blame the flag
                raise ConfigError(which, exposed[0], f"a loopback endpoint, or {exposed[0]} "
                                  "with mutual TLS (--tls-dir) or with plain TCP asked for "
                                  "explicitly (--insecure)")
            raise ConfigError("zenoh.security", sec_mode, "mutual TLS (--tls-dir / [tls]) for "
                              f"the non-loopback endpoint {exposed[0]}, or plain TCP asked for "
                              "explicitly: security = 'none' / --insecure")
        security.warn_unauthenticated(exposed, "this Zenoh session")
    return make_config(
        mode=mode,
        connect=connect,
        listen=listen,
        multicast_scouting=scouting,
        extra=extra,
        base=base,
        tls=files,
        acl=acl,
    )


def _acl(args: argparse.Namespace | None, t: Mapping[str, Any], mode: str | None,
         dir_hosts: list[str], dir_devices: list[str]) -> dict[str, Any]:
    role = t.get("role", "router" if mode == "router" else "host")
    if role not in ROLES:
        raise ConfigError("zenoh.acl.role", role, " | ".join(ROLES))
    flag_cmd = getattr(args, "command_cn", None) if args is not None else None
    flag_dev = getattr(args, "device_cn", None) if args is not None else None
    commanders = flag_cmd or _cn_list("zenoh.acl.command_from", t.get("command_from")) \
        or dir_hosts or [security.HOST_CN]
    if role == "device":
        prefix = t.get("prefix", "pt")
        dev_id = t.get("device_id")
        if not isinstance(prefix, str) or not prefix:
            raise ConfigError("zenoh.acl.prefix", prefix, "the link's key prefix")
        if isinstance(dev_id, bool) or not isinstance(dev_id, int) or not 0 <= dev_id <= 0xFFFF:
            raise ConfigError("zenoh.acl.device_id", dev_id, "the device id 0..65535")
        return security.device_acl(prefix, dev_id, commanders)
    devices = flag_dev or _cn_list("zenoh.acl.state_from", t.get("state_from")) or dir_devices
    return security.host_acl("**", commanders, devices)


def device_section(link: ZenohLinkConfig, device_id: int) -> dict[str, Any]:
    """The security part of a device's Zenoh section from its validated link config
    (:class:`pi_thimble.config.ZenohLinkConfig`): ``security``, ``tls``, ``acl``
    (role device, its prefix and id). Merged into the section given to :func:`config_from`."""
    out: dict[str, Any] = {"security": link.security}
    if link.tls is not None:
        out["tls"] = {"ca": link.tls.ca, "cert": link.tls.cert, "key": link.tls.key,
                      "verify_name": link.tls.verify_name}
    out["acl"] = {"enabled": link.acl.enabled, "role": "device", "prefix": link.prefix,
                  "device_id": int(device_id), "command_from": list(link.acl.command_from)}
    return out


__all__ = ["MODES", "ROLES", "add_zenoh_arguments", "config_from", "device_section",
           "make_config"]
