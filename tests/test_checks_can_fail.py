"""A guard against tests that cannot fail: every test function of `tests/` and `hil_tests/`
(parsed with ``ast``, never imported) must

1. check something: an ``assert``, a ``raise``, ``pytest.raises`` / ``pytest.warns`` /
   ``pytest.fail``, a call of an ``assert*`` function (``np.testing.assert_allclose``),
   ``subprocess.run(..., check=True)``, or a call of a helper that checks: a function or
   method defined anywhere in the suite (test modules, conftests, helper modules) whose body
   does one of these, directly or through another such helper. Helpers are matched by name,
   also through attribute calls (``host.wait_for(...)``);
2. use every value it assigns: a local assigned by ``x = ...`` (or ``x: T = ...``,
   ``(x := ...)``) and never read anywhere in the test (an ``assert``, its message, a
   ``print``, a nested function or comprehension all count as reads) is an error. Names
   starting with ``_`` are exempt (the usual "unused on purpose").

The rare legitimate exception says why, on the ``def`` line (or the line above it or its
decorators) for rule 1, or on the assignment's line for rule 2::

    def test_imports():  # guard: no-assert: importing is the check (ImportError fails it)
    x = f()  # guard: unused: the call's side effect is what the test needs

Blind spots (what this cannot see, by design: it stays a small syntactic check):
- a vacuous check passes: ``assert x == x``, ``assert 0 < y < 1e9``, a bound far looser than
  the one the test is named for, a helper whose assertion is unrelated to the value;
- a helper is trusted by its name: any function of the suite that checks makes every call
  of a function of that name count as a check, also an unrelated method of that name;
- a value that is only printed or recorded counts as used (figures are reported on purpose),
  and so does a value kept in a container: a dict entry (``f["safe_states"] = ...``) that is
  computed and never asserted is not seen, as long as the dict is read somewhere;
- names bound by unpacking (``m, rec = run.metrics()``), ``for``, ``with``, ``except`` and
  comprehensions are not checked, nor attributes, globals and code outside test functions
  (fixtures, helpers);
- a value used only to compute another unused value is flagged only at the end of the chain
  (``a = f(); b = a + 1``: ``b`` is flagged, ``a`` is not).
"""

from __future__ import annotations

import ast
import io
import re
import tokenize
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SUITES = ("tests", "hil_tests")
#: the opt-out comments; the reason after the colon is required
OPT_OUT = re.compile(r"#\s*guard:\s*(no-assert|unused):\s*(\S.*)$")
#: calls that check by themselves (``pytest.raises`` and friends: their attribute name)
CHECK_CALLS = {"raises", "warns", "fail", "deprecated_call"}

Function = ast.FunctionDef | ast.AsyncFunctionDef


def suite_files() -> list[Path]:
    out: list[Path] = []
    for d in SUITES:
        out += sorted(p for p in (ROOT / d).rglob("*.py") if "node_modules" not in p.parts)
    return out


def _callee(call: ast.Call) -> str:
    f = call.func
    if isinstance(f, ast.Name):
        return f.id
    if isinstance(f, ast.Attribute):
        return f.attr
    return ""


def _calls_named(node: ast.AST) -> set[str]:
    """Names of every function called inside ``node`` (``f()`` → f, ``a.b.f()`` → f)."""
    return {_callee(n) for n in ast.walk(node) if isinstance(n, ast.Call)}


def _checks_directly(fn: ast.AST) -> bool:
    for n in ast.walk(fn):
        if isinstance(n, (ast.Assert, ast.Raise)):
            return True
        if isinstance(n, ast.Call):
            name = _callee(n)
            if name in CHECK_CALLS or name.startswith("assert"):
                return True
            if any(k.arg == "check" and isinstance(k.value, ast.Constant)
                   and k.value.value is True for k in n.keywords):
                return True
    return False


def checking_helpers(trees: dict[Path, ast.Module]) -> set[str]:
    """Names of every function of the suite that checks, directly or through another one
    (a fixed point over the call graph, by name)."""
    defs: dict[str, list[ast.AST]] = {}
    for tree in trees.values():
        for n in ast.walk(tree):
            if isinstance(n, Function):
                defs.setdefault(n.name, []).append(n)
    checking = {name for name, fns in defs.items() if any(_checks_directly(f) for f in fns)}
    changed = True
    while changed:
        changed = False
        for name, fns in defs.items():
            if name not in checking and any(_calls_named(f) & checking for f in fns):
                checking.add(name)
                changed = True
    return checking


def opt_outs(source: str) -> dict[int, tuple[str, str]]:
    """line → (rule, reason) of every opt-out comment."""
    out: dict[int, tuple[str, str]] = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            m = OPT_OUT.search(tok.string)
            if m:
                out[tok.start[0]] = (m.group(1), m.group(2).strip())
    return out


def _test_functions(tree: ast.Module) -> Iterator[Function]:
    for n in tree.body:
        if isinstance(n, Function) and n.name.startswith("test"):
            yield n
        elif isinstance(n, ast.ClassDef) and n.name.startswith("Test"):
            for m in n.body:
                if isinstance(m, Function) and m.name.startswith("test"):
                    yield m


class _Locals(ast.NodeVisitor):
    """Single-name assignments and every read of a name in one test function (nested
    functions and lambdas included); a class body's names are attributes, only its reads
    count."""

    def __init__(self) -> None:
        self.stored: dict[str, int] = {}
        self.loaded: set[str] = set()

    def visit_Assign(self, node: ast.Assign) -> None:
        for t in node.targets:
            if isinstance(t, ast.Name):
                self.stored.setdefault(t.id, node.lineno)
        self.generic_visit(node)

    def visit_AnnAssign(self, node: ast.AnnAssign) -> None:
        if isinstance(node.target, ast.Name) and node.value is not None:
            self.stored.setdefault(node.target.id, node.lineno)
        self.generic_visit(node)

    def visit_NamedExpr(self, node: ast.NamedExpr) -> None:
        self.stored.setdefault(node.target.id, node.lineno)
        self.generic_visit(node)

    def visit_ClassDef(self, node: ast.ClassDef) -> None:
        self.loaded.update(n.id for n in ast.walk(node)
                           if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Load))

    def visit_Name(self, node: ast.Name) -> None:
        if not isinstance(node.ctx, ast.Store):
            self.loaded.add(node.id)


def unused_locals(fn: Function) -> list[tuple[str, int]]:
    """(name, line) of the locals assigned in ``fn`` and never read."""
    v = _Locals()
    for stmt in fn.body:
        v.visit(stmt)
    declared = {name for n in ast.walk(fn) if isinstance(n, (ast.Global, ast.Nonlocal))
                for name in n.names}
    return [(name, line) for name, line in v.stored.items()
            if not name.startswith("_") and name not in declared and name not in v.loaded]


def check_module(tree: ast.Module, source: str, helpers: set[str]
                 ) -> list[tuple[int, str, str]]:
    """(line, test, what) of every finding in one test module."""
    opts = opt_outs(source)
    out: list[tuple[int, str, str]] = []
    for fn in _test_functions(tree):
        first = min([d.lineno for d in fn.decorator_list] + [fn.lineno])
        opted = {opts[ln][0] for ln in range(first - 1, fn.lineno + 1) if ln in opts}
        if "no-assert" not in opted and not _checks_directly(fn) \
                and not _calls_named(fn) & helpers:
            out.append((fn.lineno, fn.name, "checks nothing (no assert, no pytest.raises/fail, "
                        "no call of a checking helper)"))
        for name, line in unused_locals(fn):
            if opts.get(line, ("", ""))[0] != "unused":
                out.append((line, fn.name, f"`{name}` is assigned and never read"))
    return out


def findings() -> list[str]:
    trees: dict[Path, ast.Module] = {}
    sources: dict[Path, str] = {}
    for p in suite_files():
        sources[p] = p.read_text(encoding="utf-8")
        trees[p] = ast.parse(sources[p], filename=str(p))
    helpers = checking_helpers(trees)
    bad: list[str] = []
    for p, tree in trees.items():
        if p.name.startswith("test_"):
            bad += [f"{p.relative_to(ROOT)}:{line} {name}: {what}"
                    for line, name, what in check_module(tree, sources[p], helpers)]
    return bad


def test_every_test_checks_something_and_uses_what_it_assigns() -> None:
    bad = findings()
    assert not bad, "tests that cannot fail for what they compute:\n" + "\n".join(bad)


EXAMPLE = '''
import pytest
def helper_checks(x):
    assert x
def helper_of_helper(x):
    helper_checks(x)
def test_nothing():
    x = 1 + 1
def test_unused_value(run):
    safe_outside = sum(run)
    assert run
def test_reported(run):
    figure = max(run)
    print(figure)
    assert run
def test_helper(run):
    helper_of_helper(run)
def test_raises():
    with pytest.raises(ValueError):
        int("x")
def test_numpy(np):
    np.testing.assert_allclose(1.0, 1.0)
def test_opted_out():  # guard: no-assert: importing is the check
    import os
def test_unused_opted_out(run):
    y = run.pop()  # guard: unused: the pop is the point
    assert run
'''


def test_the_guard_sees_what_it_is_for() -> None:
    """The guard's own positive control: each rule fires on a small example, and each
    opt-out silences only its own finding."""
    tree = ast.parse(EXAMPLE)
    got = check_module(tree, EXAMPLE, checking_helpers({Path("example.py"): tree}))
    assert sorted((name, what.split()[0]) for _, name, what in got) == [
        ("test_nothing", "`x`"), ("test_nothing", "checks"), ("test_unused_value",
                                                               "`safe_outside`")], got
