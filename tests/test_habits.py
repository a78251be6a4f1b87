"""Habits that hold themselves: checks over the project's own code (host, sim, pi_thimble).

- no silent broad except: an ``except Exception`` / ``BaseException`` / bare ``except`` whose
  body is only ``pass``;
- a broad except that does not re-raise says why on its line (a comment; ruff's BLE001 is
  selected, so the comment is ``# noqa: BLE001 - why``);
- no private name (``_x``, not dunders) imported from another module of the project;
- every logger is ``logging.getLogger(__name__)``;
- an import of a project module inside a function says why it is deferred (a comment with
  "deferred" on its line): heavy or optional dependencies only.

Blind spots: the checks read the syntax tree, not behaviour — a handler that logs nothing but
has a comment passes, an ``except (ValueError, Exception)`` tuple is not seen as broad, and a
private attribute reached through a module object (``mod._x``) is not an import.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SOURCES = (ROOT / "host", ROOT / "sim", ROOT / "firmware" / "pi_thimble")
PROJECT = ("host", "sim", "pi_thimble")


def _files() -> Iterator[tuple[Path, list[str], ast.Module]]:
    for root in SOURCES:
        for p in sorted(root.rglob("*.py")):
            src = p.read_text()
            yield p.relative_to(ROOT), src.splitlines(), ast.parse(src)


def _broad(h: ast.ExceptHandler) -> bool:
    t = h.type
    return t is None or (isinstance(t, ast.Name) and t.id in ("Exception", "BaseException"))


def test_no_silent_broad_except() -> None:
    bad = [f"{p}:{h.lineno}" for p, _, tree in _files() for h in ast.walk(tree)
           if isinstance(h, ast.ExceptHandler) and _broad(h)
           and all(isinstance(b, ast.Pass) for b in h.body)]
    assert not bad, f"broad excepts that swallow silently (log or count, and say why): {bad}"


def test_broad_excepts_say_why() -> None:
    bad = []
    for p, lines, tree in _files():
        for h in ast.walk(tree):
            if not (isinstance(h, ast.ExceptHandler) and _broad(h)):
                continue
            if any(isinstance(n, ast.Raise) for b in h.body for n in ast.walk(b)):
                continue  # re-raised (possibly as another error): nothing is swallowed
            line = lines[h.lineno - 1]
            if "#" not in line or len(line.split("#", 1)[1].split()) < 3:
                bad.append(f"{p}:{h.lineno}: {line.strip()}")
    assert not bad, "broad excepts without the reason on their line:\n" + "\n".join(bad)


def test_no_private_names_imported_across_modules() -> None:
    bad = [f"{p}:{n.lineno}: from {n.module} import {a.name}"
           for p, _, tree in _files() for n in ast.walk(tree)
           if isinstance(n, ast.ImportFrom) and n.module and n.module.split(".")[0] in PROJECT
           for a in n.names if a.name.startswith("_") and not a.name.startswith("__")]
    assert not bad, "private names imported across modules (make them public):\n" + "\n".join(bad)


def test_every_logger_is_named_after_its_module() -> None:
    bad = [f"{p}:{n.lineno}: {ast.unparse(n)}" for p, _, tree in _files() for n in ast.walk(tree)
           if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute)
           and n.func.attr == "getLogger"
           and not (len(n.args) == 1 and isinstance(n.args[0], ast.Name)
                    and n.args[0].id == "__name__")]
    assert not bad, "loggers not named logging.getLogger(__name__):\n" + "\n".join(bad)


def test_deferred_imports_say_why() -> None:
    bad = []
    for p, lines, tree in _files():
        for fn in ast.walk(tree):
            if not isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
                continue
            for n in ast.walk(fn):
                if not isinstance(n, ast.Import | ast.ImportFrom):
                    continue
                mod = n.module if isinstance(n, ast.ImportFrom) else n.names[0].name
                if not mod or mod.split(".")[0] not in PROJECT:
                    continue
                text = " ".join(lines[n.lineno - 2:n.end_lineno])
                if "deferred" not in text:
                    bad.append(f"{p}:{n.lineno}: {lines[n.lineno - 1].strip()}")
    assert not bad, (f"{len(bad)} imports of project modules inside functions without a "
                     "'deferred: why' comment (import at module level unless a heavy or "
                     "optional dependency needs it):\n" + "\n".join(bad))
