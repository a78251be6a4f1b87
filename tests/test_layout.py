"""The repository's shape: packages import, CLIs answer --help, missing parts say so."""

import subprocess
import sys


def test_packages_import():
    import pi_thimble  # noqa: F401

    import host.bridge  # noqa: F401
    import host.controller  # noqa: F401
    import sim  # noqa: F401


def test_thimble_host_help():
    out = subprocess.run(
        [sys.executable, "-m", "host.cli.main", "--help"],
        capture_output=True, text=True, timeout=60, check=True,
    )
    assert "experiment" in out.stdout and "demo" in out.stdout


def test_no_file_points_outside_the_repository():
    """The repository explains itself: no reference to a design file that is not in it, to
    an issue tracker's numbers, or to a folder beside the checkout."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    out = subprocess.run(["git", "ls-files"], cwd=root, capture_output=True, text=True,
                         timeout=60, check=True).stdout.split()
    # the pattern is assembled from parts so that this file does not name what it forbids
    design, contracts, shared = "DES" "IGN", "CONTR" "ACTS", "sha" "red"
    pat = re.compile(rf"{design}\.md|{design} §|{contracts}\.md|\b[Ii]ssue #?\d+"
                     rf"|\.\./{shared}/|/work/{shared}")
    bad = []
    for name in out:
        p = root / name
        if p.suffix not in (".py", ".md", ".toml", ".sh", ".service", ".txt", ".json", "") \
                or not p.is_file():
            continue
        try:
            text = p.read_text("utf-8")
        except UnicodeDecodeError:
            continue
        for i, line in enumerate(text.splitlines(), 1):
            if pat.search(line):
                bad.append(f"{name}:{i}: {line.strip()[:100]}")
    assert not bad, "\n".join(bad)
