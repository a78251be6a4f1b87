"""A run's outcome as the user sees it: figures made JSON-clean, every failure printed loudly,
and the exit code (docs/cli.md). Light on purpose: the CLI imports it for every command."""

from __future__ import annotations

import math
import sys
from typing import Any

import numpy as np

__all__ = ["clean", "report_failures"]


def clean(x: Any) -> Any:
    """``x`` with non-finite floats as None and numpy scalars as Python ones (for JSON)."""
    if isinstance(x, dict):
        return {k: clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [clean(v) for v in x]
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def report_failures(label: str, failures: list[str], check: bool) -> int:
    """Print each failure to stderr; the exit code (1 with ``check`` and failures, else 0)."""
    for f in failures:
        print(f"FAILED: {label}: {f}", file=sys.stderr)
    if not failures:
        print(f"{label}: ok (no drop, pads in contact, target reached, goals met)",
              file=sys.stderr)
    return 1 if (check and failures) else 0
