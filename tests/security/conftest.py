"""Fixtures of the security tests: the credentials (``pki``) made once per session in a
temporary folder by host.ops.pki (see _pki.py)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest


def load_pki_helpers():
    """tests/security/_pki.py as a module (loaded by path, registered once)."""
    name = "_security_pki"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name("_pki.py"))
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


@pytest.fixture(scope="session")
def pki(tmp_path_factory: pytest.TempPathFactory):
    return load_pki_helpers().make_pki(tmp_path_factory.mktemp("pki"))


@pytest.fixture(scope="session")
def helpers():
    """The helper module tests/security/_pki.py."""
    return load_pki_helpers()
