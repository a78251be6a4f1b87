"""The architecture's contracts hold (import-linter, configured in pyproject.toml and explained in
docs/architecture.md), and they have teeth: a forbidden import added to a copy of the tree, or a
contract naming a module that no longer exists, makes `lint-imports` fail."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
LINT = Path(sys.executable).parent / "lint-imports"


def _lint(cwd: Path, pythonpath: str) -> subprocess.CompletedProcess[str]:
    if not LINT.exists():
        pytest.fail("lint-imports is not installed here (import-linter is pinned in "
                    "requirements.lock)")
    env = {**os.environ, "PYTHONPATH": pythonpath}
    return subprocess.run([str(LINT), "--no-cache"], capture_output=True, text=True,
                          timeout=240, cwd=cwd, env=env)


def test_import_contracts_are_kept() -> None:
    r = _lint(ROOT, f"{ROOT}{os.pathsep}{ROOT / 'firmware'}")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "0 broken" in r.stdout, r.stdout


@pytest.fixture(scope="module")
def tree_copy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The packages and the contracts, copied (so that they can be broken)."""
    dst = tmp_path_factory.mktemp("tree")
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for part in ("host", "sim"):
        shutil.copytree(ROOT / part, dst / part, ignore=ignore)
    shutil.copytree(ROOT / "firmware/pi_thimble", dst / "firmware/pi_thimble", ignore=ignore)
    shutil.copy(ROOT / "pyproject.toml", dst / "pyproject.toml")
    return dst


def _lint_copy(tree: Path) -> subprocess.CompletedProcess[str]:
    return _lint(tree, f"{tree}{os.pathsep}{tree / 'firmware'}")


def test_a_forbidden_import_breaks_a_contract(tree_copy: Path) -> None:
    target = tree_copy / "firmware/pi_thimble/protocol.py"
    original = target.read_text()
    try:
        target.write_text(original + "\nimport host.bridge.client  # noqa\n")
        r = _lint_copy(tree_copy)
        assert r.returncode != 0, r.stdout
        assert "pi_thimble is not allowed to import host" in r.stdout, r.stdout
        assert "pi_thimble.protocol -> host.bridge.client" in r.stdout, r.stdout
    finally:
        target.write_text(original)


def test_an_upward_import_breaks_the_layers(tree_copy: Path) -> None:
    target = tree_copy / "host/controller/team_controller.py"
    original = target.read_text()
    try:
        target.write_text(original + "\nimport host.session.loop  # noqa\n")
        r = _lint_copy(tree_copy)
        assert r.returncode != 0, r.stdout
        assert "BROKEN" in r.stdout and "host.session.loop" in r.stdout, r.stdout
    finally:
        target.write_text(original)


def test_the_session_reading_the_truth_breaks_a_contract(tree_copy: Path) -> None:
    # the emulator's ground truth is for the reports: the session never imports it
    target = tree_copy / "host/session/thimble_part.py"
    original = target.read_text()
    try:
        target.write_text(original + "\nimport pi_thimble.emulator.truth  # noqa\n")
        r = _lint_copy(tree_copy)
        assert r.returncode != 0, r.stdout
        assert "host.session.thimble_part -> pi_thimble.emulator.truth" in r.stdout, r.stdout
    finally:
        target.write_text(original)


def test_a_contract_on_a_missing_module_fails(tree_copy: Path) -> None:
    moved = tree_copy / "host/ops"
    aside = tree_copy / "host/ops_renamed"
    moved.rename(aside)
    try:
        r = _lint_copy(tree_copy)
        assert r.returncode != 0, r.stdout + r.stderr
        assert "host.ops" in r.stdout + r.stderr, r.stdout + r.stderr
    finally:
        aside.rename(moved)


def test_the_architecture_doc_is_generated_from_todays_graph() -> None:
    r = subprocess.run([sys.executable, str(ROOT / "scripts/gen_architecture.py"), "--check"],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
