"""Real Zenoh sessions on loopback (in this process): mutual TLS refuses peers without a
certificate, with another CA's, or with an expired one; the host's access control accepts
thimble states only from thimble certificates and other puts only from host certificates."""

from __future__ import annotations

import argparse
import threading
import time

import pytest
import zenoh
from pi_thimble import zenoh_config
from pi_thimble.security import TlsFiles


def wait(pred, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            return False
        time.sleep(0.02)
    return True


def peers(s) -> int:
    return len(list(s.info.peers_zid()))


class Inbox:
    """Counts samples by key (called on Zenoh's callback thread)."""

    def __init__(self) -> None:
        self.keys: list[str] = []
        self.lock = threading.Lock()

    def __call__(self, sample) -> None:
        with self.lock:
            self.keys.append(str(sample.key_expr))

    def count(self, key: str) -> int:
        with self.lock:
            return self.keys.count(key)


@pytest.fixture
def opened():
    sessions = []

    def open_(conf):
        s = zenoh.open(conf)
        sessions.append(s)
        return s

    yield open_
    for s in reversed(sessions):
        s.close()


def test_mtls_admits_the_ca_certified_peer_and_refuses_the_others(pki, helpers, opened):
    ep = f"tls/127.0.0.1:{helpers.free_port()}"
    dev = opened(helpers.zenoh_peer_config([], pki.files("device"), listen=[ep]))
    ok = opened(helpers.zenoh_peer_config([ep], pki.files("host")))
    assert wait(lambda: peers(ok) == 1 and peers(dev) == 1, 10.0), "the host did not connect"
    refused = {
        "no certificate": helpers.zenoh_peer_config([ep], ca_only=str(pki.host / "ca.pem")),
        "another CA": helpers.zenoh_peer_config([ep], pki.files("foreign_host")),
        "another CA, trusting ours": helpers.zenoh_peer_config([ep], TlsFiles(
            str(pki.host / "ca.pem"), str(pki.foreign_host / "cert.pem"),
            str(pki.foreign_host / "key.pem"))),
        "expired": helpers.zenoh_peer_config([ep], pki.files("expired_host")),
    }
    for what, conf in refused.items():
        s = opened(conf)
        assert not wait(lambda s=s: peers(s) > 0, 1.5), f"peer with {what} was admitted"
        assert peers(dev) == 1, what


def test_verify_name_refuses_a_server_without_the_endpoints_san(pki, helpers, opened,
                                                                tmp_path):
    """The connecting side checks the listener's SAN against the endpoint's host."""
    from host.ops import pki as hpki

    store = hpki.KeyStore(pki.root)
    saved = hpki.DEFAULT_SANS
    hpki.DEFAULT_SANS = ()  # a certificate for the Pi's LAN address only
    try:
        creds = store.issue(tmp_path / "lan-only", "pt-thimble-lan", sans=["10.9.8.7"])
    finally:
        hpki.DEFAULT_SANS = saved
    ep = f"tls/127.0.0.1:{helpers.free_port()}"
    opened(helpers.zenoh_peer_config([], TlsFiles(str(creds.ca), str(creds.cert),
                                                  str(creds.key)), listen=[ep]))
    strict = opened(helpers.zenoh_peer_config([ep], pki.files("host")))
    assert not wait(lambda: peers(strict) > 0, 1.5)
    lax = opened(helpers.zenoh_peer_config([ep], pki.files("host", verify_name=False)))
    assert wait(lambda: peers(lax) == 1, 10.0)


def test_host_acl_takes_states_only_from_thimbles_and_other_puts_only_from_hosts(
        pki, helpers, opened):
    ep = f"tls/127.0.0.1:{helpers.free_port()}"
    ap = argparse.ArgumentParser()
    zenoh_config.add_zenoh_arguments(ap)
    args = ap.parse_args(["--tls-dir", str(pki.root), "--listen", ep])
    host = opened(zenoh_config.config_from(args, None))
    inbox = Inbox()
    sub = host.declare_subscriber("pt/**", inbox)
    thimble = opened(helpers.zenoh_peer_config([ep], pki.files("device")))
    other_host = opened(helpers.zenoh_peer_config([ep], pki.files("router")))
    assert wait(lambda: peers(host) == 2, 10.0)
    time.sleep(0.5)  # the subscription reaches both peers
    for _ in range(10):
        thimble.put("pt/thimble/3/state", b"s")
        thimble.put("pt/thimble/3/cmd", b"c")
        thimble.put("pt/operator/fingertips", b"o")
        other_host.put("pt/operator/fingertips", b"o")
        time.sleep(0.01)
    assert wait(lambda: inbox.count("pt/thimble/3/state") == 10
                and inbox.count("pt/operator/fingertips") == 10, 5.0), inbox.keys
    time.sleep(0.3)
    assert inbox.count("pt/thimble/3/cmd") == 0
    assert inbox.count("pt/operator/fingertips") == 10  # the router's only, not the thimble's
    sub.undeclare()
