"""Figures like the paper's Figs. 6–8: desired (blue) against actual (green), and the error.

matplotlib with the Agg backend (no display needed); one PNG per experiment. (i) and (ii) show
the whole run after the grasp (lift-off and the prelude move at t < 0) with the paper's window
(the profile) shaded.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

DESIRED, ACTUAL, ERROR = "tab:blue", "tab:green", "tab:red"


def _pair(ax_v, ax_e, t, vd, va, label: str, unit: str) -> None:
    ax_v.plot(t, vd, color=DESIRED, lw=1.2, label="desired")
    ax_v.plot(t, va, color=ACTUAL, lw=1.0, ls="--", label="actual")
    ax_v.set_ylabel(f"{label} [{unit}]")
    ax_v.grid(alpha=0.3)
    ax_v.legend(loc="best", fontsize=8)
    ax_e.plot(t, va - vd, color=ERROR, lw=0.8)
    ax_e.set_ylabel(f"error {label} [{unit}]")
    ax_e.set_xlabel("time [s]")
    ax_e.grid(alpha=0.3)


def _shade(axes, t: np.ndarray, window: np.ndarray | None) -> None:
    """Shade the paper's window (a boolean mask over t) on every axis."""
    if window is None or not np.any(window):
        return
    t0, t1 = float(t[window][0]), float(t[window][-1])
    for a in np.ravel(axes):
        a.axvspan(t0, t1, color="0.9", zorder=0, lw=0,
                  label="paper's window" if a is np.ravel(axes)[0] else None)


def figure_i(series: dict[str, np.ndarray], path: Path, title: str = "") -> Path:
    """Fig. 6: cooperative linear velocity, y and z: desired vs actual (top), error (bottom)."""
    t, vd, va = series["t"], series["v_c_d"], series["v_c"]
    fig, ax = plt.subplots(2, 2, figsize=(10, 6), sharex=True)
    for col, (k, name) in enumerate(((1, "v_c,y"), (2, "v_c,z"))):
        _pair(ax[0, col], ax[1, col], t, vd[:, k], va[:, k], name, "m/s")
    _shade(ax, t, series.get("window"))
    ax[0, 0].legend(loc="best", fontsize=8)
    fig.suptitle(title or "Experiment (i): cooperative translation")
    return _save(fig, path)


def figure_ii(series: dict[str, np.ndarray], path: Path, title: str = "") -> Path:
    """Fig. 7: cooperative angular velocity about z: desired vs actual (left), error (right)."""
    t, wd, wa = series["t"], series["w_c_d"], series["w_c"]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    _pair(ax[0], ax[1], t, wd, wa, "ω_c,z", "rad/s")
    _shade(ax, t, series.get("window"))
    ax[0].legend(loc="best", fontsize=8)
    ax[0].set_xlabel("time [s]")
    fig.suptitle(title or "Experiment (ii): cooperative rotation")
    return _save(fig, path)


def figure_iii(series: dict[str, np.ndarray], path: Path, title: str = "") -> Path:
    """Fig. 8: relative velocity along the grasp line (pair 1), approach (left) and
    manipulation (right) phases: desired vs actual (top), error (bottom); squeeze inset."""
    t, vd, va, phase = series["t"], series["v_r_d"], series["v_r"], series["phase"]
    fig, ax = plt.subplots(3, 2, figsize=(10, 8), sharex="col")
    for col, (ph, name) in enumerate(((0, "approach"), (1, "manipulation"))):
        sel = phase == ph if ph == 1 else phase <= 0
        _pair(ax[0, col], ax[1, col], t[sel], vd[sel], va[sel], "v_r,y", "m/s")
        ax[0, col].set_title(name)
        ax[2, col].plot(t[sel], series["squeeze"][sel], color="k", lw=1.0)
        ax[2, col].set_ylabel("squeeze [N]")
        ax[2, col].set_xlabel("time [s]")
        ax[2, col].grid(alpha=0.3)
    fig.suptitle(title or "Experiment (iii): relative approach and hold")
    return _save(fig, path)


def _save(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
