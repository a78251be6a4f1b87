"""The project's small PKI for mutual TLS between the host, the thimbles and a router.

One project CA signs one leaf certificate per identity. Identities live in the subject's
common name (CN), which is what Zenoh's access control matches (``cert_common_names``)::

    pt-ca                  the project CA (self-signed, basicConstraints CA:true, pathlen 0)
    pt-host                the host (thimble-host run/devices/bridge/router); ``pt-host-<name>``
                           for a second host identity (``keys issue --host <name>``)
    pt-thimble-<device>    one thimble (``keys issue <device>``), e.g. pt-thimble-thumb
    pt-router-<name>       a Zenoh router (``keys issue --router <name>``)

Keys are EC P-256 (ECDSA with SHA-256), which rustls (Zenoh's TLS) verifies for TLS 1.3 and 1.2.
Leaf certificates carry digitalSignature (ECDHE-ECDSA needs no keyEncipherment),
extendedKeyUsage serverAuth + clientAuth (every peer both listens and connects), and
subjectAltNames: ``localhost`` and ``127.0.0.1`` always, plus the names given with ``--san``
(a DNS name or an IP address). Zenoh checks the server's certificate against the host name or
IP of the ``tls/<host>:<port>`` endpoint it connects to when ``verify_name_on_connect`` is true,
so a Pi's certificate needs its hostname and/or its IP address as SANs.

Directory layout (what ``thimble-host deploy --credentials`` relies on)::

    <dir>/ca/{ca.pem, ca.key}
    <dir>/host/{ca.pem, cert.pem, key.pem}
    <dir>/devices/<device>/{ca.pem, cert.pem, key.pem}
    <dir>/routers/<name>/{ca.pem, cert.pem, key.pem}

Directories are created 0700, private keys written 0600 (atomically: temp file, fsync,
rename), certificates 0644; nothing is overwritten without ``force``. The store refuses a
directory inside a git work tree unless git ignores it, so keys never land in the repository.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import re
import subprocess
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TypedDict, Unpack

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from pi_thimble.atomic import atomic_write

from host.errors import BridgeError

#: CN of the project CA, of the host, and the prefixes of thimble and router CNs.
CA_CN = "pt-ca"
HOST_CN = "pt-host"
DEVICE_CN_PREFIX = "pt-thimble-"
ROUTER_CN_PREFIX = "pt-router-"
#: the SANs every leaf carries (loopback development and tests)
DEFAULT_SANS: tuple[str, ...] = ("localhost", "127.0.0.1")
#: default validity [days]
CA_DAYS = 3650
LEAF_DAYS = 825
#: environment variable naming the keys directory
KEYS_DIR_ENV = "THIMBLE_KEYS_DIR"

_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,47}$")
_DNS_RE = re.compile(r"^(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
                     r"(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$")


class PkiError(BridgeError, RuntimeError):
    """A key-store operation was refused or failed; the message names what and why."""


# ----------------------------------------------------------------------------- pure parts


def check_name(field: str, name: str) -> str:
    """A device/host/router name: 1..48 of [A-Za-z0-9_.-], starting alphanumeric."""
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise PkiError(f"{field} {name!r} is not allowed; allowed: 1..48 characters of "
                       "A-Z a-z 0-9 _ . - starting with a letter or digit")
    return name


def device_cn(device: str) -> str:
    """``pt-thimble-<device>``."""
    return DEVICE_CN_PREFIX + check_name("device", device)


def host_cn(name: str | None = None) -> str:
    """``pt-host`` (name None) or ``pt-host-<name>``."""
    return HOST_CN if not name else f"{HOST_CN}-{check_name('host name', name)}"


def router_cn(name: str) -> str:
    """``pt-router-<name>``."""
    return ROUTER_CN_PREFIX + check_name("router name", name)


def parse_san(text: str) -> x509.GeneralName:
    """``192.168.1.20`` → an IPAddress SAN, ``thumb-pi.local`` → a DNSName SAN."""
    try:
        return x509.IPAddress(ipaddress.ip_address(text))
    except ValueError:
        pass
    if not _DNS_RE.match(text):
        raise PkiError(f"--san {text!r} is not allowed; allowed: an IP address or a DNS name")
    return x509.DNSName(text)


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "pi-thimble"),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def new_key() -> ec.EllipticCurvePrivateKey:
    """A fresh EC P-256 private key."""
    return ec.generate_private_key(ec.SECP256R1())


def make_ca(cn: str = CA_CN, *, days: float = CA_DAYS, not_before: dt.datetime | None = None,
            key: ec.EllipticCurvePrivateKey | None = None
            ) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A self-signed CA: CA:true pathlen 0 (critical), keyCertSign + cRLSign (critical)."""
    key = key or new_key()
    start = not_before or (_now() - dt.timedelta(minutes=5))
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(cn)).issuer_name(_name(cn))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start).not_valid_after(start + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(
            digital_signature=True, content_commitment=False, key_encipherment=False,
            data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
            encipher_only=False, decipher_only=False), critical=True)
        .add_extension(ski, critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def make_leaf(ca_key: ec.EllipticCurvePrivateKey, ca_cert: x509.Certificate, cn: str, *,
              sans: Iterable[str] = (), days: float = LEAF_DAYS,
              not_before: dt.datetime | None = None, not_after: dt.datetime | None = None
              ) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A leaf for mutual TLS signed by the CA: CN ``cn``, SANs localhost, 127.0.0.1 and
    ``sans``; CA:false; digitalSignature; extendedKeyUsage serverAuth + clientAuth.

    not_before / not_after: explicit validity (tests make expired certificates with a
    not_after in the past); default: from 5 minutes ago for ``days`` days.
    """
    key = new_key()
    start = not_before or (_now() - dt.timedelta(minutes=5))
    end = not_after or (start + dt.timedelta(days=days))
    names: list[x509.GeneralName] = []
    for s in (*DEFAULT_SANS, *sans):
        g = parse_san(s)
        if g not in names:
            names.append(g)
    ca_ski = ca_cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(cn)).issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start).not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(
            digital_signature=True, content_commitment=False, key_encipherment=False,
            data_encipherment=False, key_agreement=False, key_cert_sign=False, crl_sign=False,
            encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                              ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
        .add_extension(x509.SubjectAlternativeName(names), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                       critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski),
                       critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    return key, cert


def key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    """PKCS#8 PEM, unencrypted (the service must start unattended; the file is 0600)."""
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def cert_pem(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def common_name(cert: x509.Certificate) -> str:
    attrs = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(attrs[0].value) if attrs else ""


def read_cert(path: str | os.PathLike[str]) -> x509.Certificate:
    try:
        return x509.load_pem_x509_certificate(Path(path).read_bytes())
    except (OSError, ValueError) as exc:
        raise PkiError(f"certificate {path}: cannot be read ({exc})") from exc


class CertSummary(TypedDict):
    """What :func:`cert_summary` tells of a certificate."""

    cn: str
    sans: list[str]  # DNS names, then IP addresses
    not_before: str  # ISO 8601 UTC
    not_after: str  # ISO 8601 UTC
    serial: str  # hex
    valid_now: bool


class CertEntry(CertSummary):
    """One certificate of a store (:meth:`KeyStore.entries`)."""

    kind: str  # "ca", "host", "device" or "router"
    name: str  # "" for the CA and the default host
    path: str


class IssueOptions(TypedDict, total=False):
    """The keyword arguments of :meth:`KeyStore.issue` after ``out_dir`` and ``cn``."""

    sans: Sequence[str]
    days: float
    force: bool
    not_before: dt.datetime | None
    not_after: dt.datetime | None


def cert_summary(cert: x509.Certificate) -> CertSummary:
    """CN, SANs, validity (ISO 8601 UTC), serial (hex) and whether it is valid now."""
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        sans = [str(v) for v in san.get_values_for_type(x509.DNSName)] + \
            [str(v) for v in san.get_values_for_type(x509.IPAddress)]
    except x509.ExtensionNotFound:
        sans = []
    now = _now()
    return {"cn": common_name(cert), "sans": sans,
            "not_before": cert.not_valid_before_utc.isoformat(),
            "not_after": cert.not_valid_after_utc.isoformat(),
            "serial": f"{cert.serial_number:x}",
            "valid_now": cert.not_valid_before_utc <= now <= cert.not_valid_after_utc}


# ----------------------------------------------------------------------------- files


def default_keys_dir() -> Path:
    """$THIMBLE_KEYS_DIR, else ~/.config/thimble-host/keys."""
    env = os.environ.get(KEYS_DIR_ENV)
    return Path(env).expanduser() if env else Path("~/.config/thimble-host/keys").expanduser()


def _git_toplevel(path: Path) -> Path | None:
    probe = path
    while not probe.exists():
        probe = probe.parent
    try:
        out = subprocess.run(["git", "-C", str(probe), "rev-parse", "--show-toplevel"],
                             capture_output=True, text=True, timeout=10, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return Path(out.stdout.strip()) if out.returncode == 0 and out.stdout.strip() else None


def check_outside_repo(path: Path) -> None:
    """Refuse a directory inside a git work tree unless git ignores it."""
    path = path.resolve()
    top = _git_toplevel(path)
    if top is None:
        return
    rel = path.relative_to(top.resolve()) if path.is_relative_to(top.resolve()) else None
    if rel is None:
        return
    probe = rel / "ca" / "ca.key"
    out = subprocess.run(["git", "-C", str(top), "check-ignore", "-q", "--no-index",
                          str(probe)], capture_output=True, timeout=10, check=False)
    if out.returncode != 0:
        raise PkiError(f"keys directory {path} is inside the git work tree {top} and not "
                       "ignored by git; allowed: a directory outside any repository (default "
                       f"~/.config/thimble-host/keys or ${KEYS_DIR_ENV}) or a git-ignored one")


def _mkdir_private(path: Path) -> None:
    path.mkdir(parents=True, exist_ok=True, mode=0o700)
    os.chmod(path, 0o700)


def write_atomic(path: Path, data: bytes, mode: int, *, force: bool = False) -> None:
    """Write ``data`` to ``path`` with ``mode`` (:func:`pi_thimble.atomic.atomic_write`);
    refuse to replace an existing file unless ``force``."""
    if path.exists() and not force:
        raise PkiError(f"{path} exists; not overwritten (use --force to replace it)")
    atomic_write(path, data, mode)


@dataclass(frozen=True)
class Credentials:
    """One identity's files: the CA certificate, its certificate and its private key."""

    ca: Path
    cert: Path
    key: Path

    @classmethod
    def in_dir(cls, d: str | os.PathLike[str]) -> Credentials:
        d = Path(d)
        return cls(d / "ca.pem", d / "cert.pem", d / "key.pem")

    def missing(self) -> list[Path]:
        return [p for p in (self.ca, self.cert, self.key) if not p.is_file()]


class KeyStore:
    """The keys directory (layout in the module docstring)."""

    def __init__(self, root: str | os.PathLike[str] | None = None, *,
                 allow_in_repo: bool = False) -> None:
        self.root = Path(root).expanduser() if root is not None else default_keys_dir()
        if not allow_in_repo:
            check_outside_repo(self.root)

    # paths
    @property
    def ca_dir(self) -> Path:
        return self.root / "ca"

    def host_dir(self, name: str | None = None) -> Path:
        return self.root / "host" if not name else self.root / "hosts" / check_name("host", name)

    def device_dir(self, device: str) -> Path:
        return self.root / "devices" / check_name("device", device)

    def router_dir(self, name: str) -> Path:
        return self.root / "routers" / check_name("router", name)

    def has_ca(self) -> bool:
        return (self.ca_dir / "ca.pem").is_file() and (self.ca_dir / "ca.key").is_file()

    def _load_ca(self) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
        if not self.has_ca():
            raise PkiError(f"no project CA in {self.ca_dir}; run `thimble-host keys init` first")
        try:
            key = serialization.load_pem_private_key((self.ca_dir / "ca.key").read_bytes(), None)
        except (OSError, ValueError, TypeError) as exc:
            raise PkiError(f"CA key in {self.ca_dir}: cannot be read ({type(exc).__name__})"
                           ) from exc
        if not isinstance(key, ec.EllipticCurvePrivateKey):
            raise PkiError(f"CA key in {self.ca_dir}: not an EC key")
        return key, read_cert(self.ca_dir / "ca.pem")

    # operations
    def init(self, *, days: float = CA_DAYS, force: bool = False) -> Path:
        """Create the project CA (refused when one exists, unless ``force``)."""
        if self.has_ca() and not force:
            raise PkiError(f"a project CA exists in {self.ca_dir}; not replaced (use --force "
                           "to replace it: every certificate it signed stops being trusted)")
        _mkdir_private(self.root)
        _mkdir_private(self.ca_dir)
        key, cert = make_ca(days=days)
        write_atomic(self.ca_dir / "ca.key", key_pem(key), 0o600, force=force)
        write_atomic(self.ca_dir / "ca.pem", cert_pem(cert), 0o644, force=force)
        return self.ca_dir / "ca.pem"

    def issue(self, out_dir: Path, cn: str, *, sans: Sequence[str] = (),
              days: float = LEAF_DAYS, force: bool = False,
              not_before: dt.datetime | None = None,
              not_after: dt.datetime | None = None) -> Credentials:
        """Sign a leaf for ``cn`` and write ca.pem, cert.pem, key.pem into ``out_dir``."""
        for s in sans:
            parse_san(s)
        ca_key, ca_cert = self._load_ca()
        creds = Credentials.in_dir(out_dir)
        if not force:
            for p in (creds.cert, creds.key):
                if p.exists():
                    raise PkiError(f"{p} exists; not overwritten (use --force to re-issue)")
        _mkdir_private(self.root)
        _mkdir_private(out_dir.parent)
        _mkdir_private(out_dir)
        key, cert = make_leaf(ca_key, ca_cert, cn, sans=sans, days=days,
                              not_before=not_before, not_after=not_after)
        write_atomic(creds.key, key_pem(key), 0o600, force=True)
        write_atomic(creds.cert, cert_pem(cert), 0o644, force=True)
        write_atomic(creds.ca, cert_pem(ca_cert), 0o644, force=True)
        return creds

    def issue_device(self, device: str, **kw: Unpack[IssueOptions]) -> Credentials:
        return self.issue(self.device_dir(device), device_cn(device), **kw)

    def issue_host(self, name: str | None = None, **kw: Unpack[IssueOptions]) -> Credentials:
        return self.issue(self.host_dir(name), host_cn(name), **kw)

    def issue_router(self, name: str, **kw: Unpack[IssueOptions]) -> Credentials:
        return self.issue(self.router_dir(name), router_cn(name), **kw)

    def entries(self) -> list[CertEntry]:
        """Every certificate in the store: kind, name, path and :func:`cert_summary`."""
        out: list[CertEntry] = []
        if (self.ca_dir / "ca.pem").is_file():
            out.append({"kind": "ca", "name": "", "path": str(self.ca_dir / "ca.pem"),
                        **cert_summary(read_cert(self.ca_dir / "ca.pem"))})
        dirs: list[tuple[str, str, Path]] = []
        if (self.root / "host" / "cert.pem").is_file():
            dirs.append(("host", "", self.root / "host"))
        for kind, sub in (("host", "hosts"), ("device", "devices"), ("router", "routers")):
            base = self.root / sub
            if base.is_dir():
                dirs += [(kind, d.name, d) for d in sorted(base.iterdir())
                         if (d / "cert.pem").is_file()]
        for kind, name, d in dirs:
            out.append({"kind": kind, "name": name, "path": str(d / "cert.pem"),
                        **cert_summary(read_cert(d / "cert.pem"))})
        return out

    def device_cns(self) -> list[str]:
        """The CNs of every thimble certificate in the store."""
        return [str(e["cn"]) for e in self.entries() if e["kind"] == "device"]


def store_cns(root: str | os.PathLike[str], kind: str) -> list[str]:
    """The CNs of the ``kind`` ("device", "host", "router") certificates under a keys
    directory (no repository check: read only)."""
    return [str(e["cn"]) for e in KeyStore(root, allow_in_repo=True).entries()
            if e["kind"] == kind]


__all__ = [
    "CA_CN", "DEFAULT_SANS", "DEVICE_CN_PREFIX", "HOST_CN", "KEYS_DIR_ENV", "ROUTER_CN_PREFIX",
    "CertEntry", "CertSummary", "Credentials", "IssueOptions", "KeyStore", "PkiError",
    "cert_pem", "cert_summary", "check_outside_repo", "common_name", "default_keys_dir",
    "device_cn", "host_cn", "key_pem", "make_ca", "make_leaf", "parse_san", "read_cert",
    "router_cn", "store_cns", "write_atomic",
]
