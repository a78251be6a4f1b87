"""Helpers shared by tests/security and hil_tests/test_security.py (loaded by path: pytest
runs in importlib mode).

Credentials made by host.ops.pki in a temporary folder (outside the repository): the
project CA with the host, two thimbles, a router and an expired host certificate, and a
second (foreign) CA with a certificate that claims the host's CN.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from pathlib import Path

from pi_thimble.net import free_port  # noqa: F401 - the tests take it from here
from pi_thimble.security import TlsFiles

from host.ops.pki import HOST_CN, KeyStore


@dataclass(frozen=True)
class Pki:
    """Paths of every identity the tests use (each a folder with ca.pem, cert.pem, key.pem)."""

    root: Path
    host: Path
    device: Path  #: thimble "dev3" (CN pt-thimble-dev3)
    other_device: Path  #: thimble "dev4"
    router: Path
    expired_host: Path  #: CN pt-host, not_after in the past
    foreign_host: Path  #: CN pt-host, signed by another CA (its ca.pem is that CA)

    def files(self, which: str, **kw: bool) -> TlsFiles:
        return TlsFiles.in_dir(getattr(self, which), **kw)


def make_pki(base: Path) -> Pki:
    store = KeyStore(base / "keys")
    store.init()
    store.issue_host()
    dev = store.issue_device("dev3")
    other = store.issue_device("dev4")
    router = store.issue_router("lab")
    now = dt.datetime.now(dt.UTC)
    expired = store.issue(base / "expired", HOST_CN, not_before=now - dt.timedelta(days=2),
                          not_after=now - dt.timedelta(hours=1))
    foreign = KeyStore(base / "foreign")
    foreign.init()
    fh = foreign.issue_host()
    return Pki(root=store.root, host=store.host_dir(), device=dev.cert.parent,
               other_device=other.cert.parent, router=router.cert.parent,
               expired_host=expired.cert.parent, foreign_host=fh.cert.parent)


def zenoh_peer_config(connect: list[str], files: TlsFiles | None = None, *,
                      ca_only: str | None = None, listen: list[str] | None = None,
                      acl: dict | None = None):
    """A peer config on loopback (scouting off): mutual TLS with ``files``, or a TLS client
    that presents no certificate and trusts ``ca_only``."""
    import json

    from pi_thimble.zenoh_config import make_config

    conf = make_config(mode="peer", connect=connect, listen=listen or [], tls=files, acl=acl)
    if ca_only is not None:
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(ca_only))
    return conf


PEM_MARKERS = ("-----BEGIN", "PRIVATE KEY")


def key_fragments(*key_files: Path) -> list[str]:
    """Distinctive base64 lines of private keys (to grep logs and outputs for)."""
    out = []
    for f in key_files:
        lines = [ln for ln in f.read_text().splitlines() if ln and not ln.startswith("-----")]
        out += [ln[:24] for ln in lines if len(ln) >= 24]
    return out
