"""The repository's shape: packages import, CLIs answer --help, missing parts say so."""

import subprocess
import sys


def test_packages_import_from_this_checkout():
    """The three packages import, and from this checkout (the editable installs of `make
    env`), not from another copy on the path."""
    from pathlib import Path

    import pi_thimble

    import host.bridge
    import host.controller
    import sim

    root = Path(__file__).resolve().parent.parent
    for mod, where in ((pi_thimble, root / "firmware" / "pi_thimble"),
                       (host.bridge, root / "host" / "bridge"),
                       (host.controller, root / "host" / "controller"), (sim, root / "sim")):
        assert Path(mod.__file__).resolve().parent == where, (mod.__name__, mod.__file__)


def test_thimble_host_help_lists_every_subcommand_the_readme_shows(capsys):
    """`thimble-host --help` lists each subcommand with a one-line description, exactly the
    set the README's command blocks use, none "not implemented yet", and each subcommand
    answers its own --help (in this process: the same parser as the tool's)."""
    import re
    from pathlib import Path

    import pytest

    from host.cli.main import main

    out = subprocess.run(
        [sys.executable, "-m", "host.cli.main", "--help"],
        capture_output=True, text=True, timeout=60, check=True,
    ).stdout
    listed = dict(re.findall(r"^    (\w+) +(\S.*)$", out, re.M))  # "    name  description"
    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    shown = set(re.findall(r"^\.venv/bin/thimble-host (\w+)", readme, re.M))
    shown |= set(re.findall(r"^\.venv/bin/thimble-host keys init && \.venv/bin/thimble-host "
                            r"(\w+)", readme, re.M))
    assert set(listed) == shown, (sorted(listed), sorted(shown))
    assert all(len(d.split()) >= 3 for d in listed.values()), listed
    assert "not implemented" not in out
    for sub in listed:
        with pytest.raises(SystemExit) as done:
            main([sub, "--help"])
        text = capsys.readouterr().out
        assert done.value.code == 0 and f"usage: thimble-host {sub}" in text, sub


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
