"""host.ops.pki and `thimble-host keys`: certificates with the usages mutual TLS needs, safe
file permissions, no silent overwrite, never inside the repository, no key material printed."""

from __future__ import annotations

import datetime as dt
import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID

from host.cli.main import main as host_main
from host.ops import pki

REPO = Path(__file__).resolve().parents[2]


def mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


def test_ca_and_leaf_extensions(tmp_path: Path) -> None:
    store = pki.KeyStore(tmp_path / "k")
    store.init()
    ca = pki.read_cert(store.ca_dir / "ca.pem")
    bc = ca.extensions.get_extension_for_class(x509.BasicConstraints)
    assert bc.critical and bc.value.ca and bc.value.path_length == 0
    ku = ca.extensions.get_extension_for_class(x509.KeyUsage).value
    assert ku.key_cert_sign and ku.crl_sign
    assert isinstance(ca.public_key(), ec.EllipticCurvePublicKey)
    assert ca.public_key().curve.name == "secp256r1"
    creds = store.issue_device("thumb", sans=["192.168.1.21", "thumb-pi.local"])
    leaf = pki.read_cert(creds.cert)
    assert pki.common_name(leaf) == "pt-thimble-thumb"
    assert leaf.issuer == ca.subject
    assert not leaf.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    ku = leaf.extensions.get_extension_for_class(x509.KeyUsage).value
    assert ku.digital_signature and not ku.key_cert_sign
    eku = leaf.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert set(eku) == {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
    san = pki.cert_summary(leaf)["sans"]
    assert set(san) == {"localhost", "thumb-pi.local", "127.0.0.1", "192.168.1.21"}
    leaf.verify_directly_issued_by(ca)
    assert (creds.ca.read_bytes() == (store.ca_dir / "ca.pem").read_bytes())
    assert pki.cert_summary(leaf)["valid_now"]


def test_names_and_sans_are_validated(tmp_path: Path) -> None:
    store = pki.KeyStore(tmp_path / "k")
    store.init()
    for bad in ("../x", "", "a b", "-x", "x" * 49):
        with pytest.raises(pki.PkiError, match="allowed"):
            store.issue_device(bad)
    with pytest.raises(pki.PkiError, match="--san 'not a name'"):
        store.issue_device("thumb", sans=["not a name"])
    assert not (store.root / "devices" / "thumb").exists()


def test_permissions_and_no_overwrite(tmp_path: Path) -> None:
    store = pki.KeyStore(tmp_path / "k")
    store.init()
    store.issue_host()
    creds = store.issue_device("index")
    for d in (store.root, store.ca_dir, store.host_dir(), store.root / "devices", creds.key.parent):
        assert mode(d) == 0o700, d
    for k in (store.ca_dir / "ca.key", store.host_dir() / "key.pem", creds.key):
        assert mode(k) == 0o600, k
        assert b"BEGIN PRIVATE KEY" in k.read_bytes()
    assert mode(creds.cert) == 0o644
    before = creds.key.read_bytes()
    with pytest.raises(pki.PkiError, match="exists; not overwritten"):
        store.issue_device("index")
    with pytest.raises(pki.PkiError, match="CA exists"):
        store.init()
    assert creds.key.read_bytes() == before
    store.issue_device("index", force=True)
    assert creds.key.read_bytes() != before and mode(creds.key) == 0o600
    assert not list(creds.key.parent.glob(".*")), "no temp files left behind"


def test_expired_certificate_can_be_made_for_tests(tmp_path: Path) -> None:
    store = pki.KeyStore(tmp_path / "k")
    store.init()
    now = dt.datetime.now(dt.UTC)
    c = store.issue(tmp_path / "k" / "old", "pt-host", not_before=now - dt.timedelta(days=2),
                    not_after=now - dt.timedelta(days=1))
    assert not pki.cert_summary(pki.read_cert(c.cert))["valid_now"]


def test_refuses_a_directory_inside_the_repository(tmp_path: Path) -> None:
    inside = REPO / "firmware" / "keys-must-not-be-here"
    with pytest.raises(pki.PkiError, match="inside the git work tree"):
        pki.KeyStore(inside)
    assert not inside.exists()
    # a scratch repository: refused, unless git ignores the folder
    repo = tmp_path / "repo"
    subprocess.run(["git", "init", "-q", str(repo)], check=True)
    with pytest.raises(pki.PkiError, match="not ignored by git"):
        pki.KeyStore(repo / "keys")
    (repo / ".gitignore").write_text("keys/\n")
    store = pki.KeyStore(repo / "keys")
    store.init()
    assert (repo / "keys" / "ca" / "ca.key").is_file()


def test_default_dir_follows_the_environment(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv(pki.KEYS_DIR_ENV, str(tmp_path / "env-keys"))
    assert pki.default_keys_dir() == tmp_path / "env-keys"
    monkeypatch.delenv(pki.KEYS_DIR_ENV)
    assert pki.default_keys_dir() == Path("~/.config/thimble-host/keys").expanduser()


def test_keys_cli_init_issue_list_never_print_key_material(tmp_path: Path, capsys,
                                                            helpers) -> None:
    d = str(tmp_path / "k")
    assert host_main(["keys", "init", "--dir", d]) == 0
    assert host_main(["keys", "issue", "thumb", "--san", "10.0.0.5", "--dir", d]) == 0
    assert host_main(["keys", "issue", "--router", "lab", "--dir", d]) == 0
    assert host_main(["keys", "issue", "--host", "laptop", "--dir", d]) == 0
    assert host_main(["keys", "list", "--dir", d]) == 0
    assert host_main(["keys", "list", "--json", "--dir", d]) == 0
    out = capsys.readouterr()
    text = out.out + out.err
    for cn in ("pt-ca", "pt-host", "pt-thimble-thumb", "pt-router-lab", "pt-host-laptop",
               "10.0.0.5"):
        assert cn in text
    keys = list(Path(d).rglob("*.key")) + list(Path(d).rglob("key.pem"))
    assert len(keys) == 5
    for marker in helpers.PEM_MARKERS:
        assert marker not in text
    for frag in helpers.key_fragments(*keys):
        assert frag not in text
    # refusals: exit 2 (usage, docs/cli.md) with the reason, nothing replaced
    key = Path(d) / "devices" / "thumb" / "key.pem"
    before = key.read_bytes()
    assert host_main(["keys", "issue", "thumb", "--dir", d]) == 2
    assert host_main(["keys", "init", "--dir", d]) == 2
    assert host_main(["keys", "issue", "--dir", d]) == 2
    err = capsys.readouterr().err
    assert "--force" in err and "DEVICE" in err
    assert key.read_bytes() == before
    inside = REPO / "keys-test-refused"
    assert host_main(["keys", "init", "--dir", str(inside)]) == 2
    assert not inside.exists()
    assert "inside the git work tree" in capsys.readouterr().err


def test_keys_cli_as_a_process(tmp_path: Path) -> None:
    env = dict(os.environ, THIMBLE_KEYS_DIR=str(tmp_path / "envk"))
    r = subprocess.run([sys.executable, "-m", "host.cli.main", "keys", "init"],
                       capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "envk" / "host" / "cert.pem").is_file()
    assert "BEGIN" not in r.stdout + r.stderr
