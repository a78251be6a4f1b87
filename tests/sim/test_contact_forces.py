"""Pad contact forces against the object's momentum balance (an independent check).

Over one control period the object's linear momentum changes by the impulse of every force on
it: m (v⁺ − v) = (Σ_pads F_i + F_support + m g) · dt. The velocities come from the free
joint's state, the forces from :meth:`MujocoTeam.pad_contact_force_vectors` and
:meth:`MujocoTeam.support_contact_force`; the balance must hold at every period, including
those in which contacts appear (closing on the object) and the object leaves the table.
"""

from __future__ import annotations

import numpy as np
import pytest

from host.experiments.config import ExperimentConfig
from host.experiments.runner import _establish_grasp, _prelude, _Run


def _obj_v(run: _Run) -> np.ndarray:
    m, d = run.team.model, run.team.data
    adr = m.jnt_dofadr[m.joint("object_free").id]
    return d.qvel[adr:adr + 3].copy()


@pytest.mark.parametrize("n", [2, 3])
def test_pad_forces_balance_the_objects_momentum(n: int) -> None:
    cfg = ExperimentConfig(name="i", n_robots=n, noise=False, settle=0.1, prelude=0.4)
    run = _Run(cfg, cfg.gap, None, 1.0)
    team = run.team
    mass = float(team.model.body_mass[team._obj_body])
    g = team.model.opt.gravity
    residuals, onset, lifted = [], 0, 0
    orig_tick = run.tick

    def checked_tick(*a, **kw):
        nonlocal onset, lifted
        v0 = _obj_v(run)
        had = np.count_nonzero(team.pad_contact_forces() > 0)
        out = orig_tick(*a, **kw)
        lhs = mass * (_obj_v(run) - v0) / run.dt - mass * g
        rhs = team.pad_contact_force_vectors().sum(axis=0) + team.support_contact_force()
        residuals.append(np.abs(lhs - rhs).max() / (1.0 + np.abs(lhs).max()))
        now = np.count_nonzero(team.pad_contact_forces() > 0)
        onset += now != had
        lifted += not team.object_on_support()
        return out

    run.tick = checked_tick  # type: ignore[method-assign]
    _establish_grasp(run)
    _prelude(run, np.array([0.0, 0.0, 0.02]))
    assert onset >= 1  # contacts appeared during the checked periods
    assert lifted > 100  # and the object was carried off the table
    assert max(residuals) < 1e-6
    # held in the air: the pads carry the weight, every pad presses
    f = team.pad_contact_forces()
    assert np.all(f > 3.0)
    np.testing.assert_allclose(team.pad_contact_force_vectors().sum(axis=0)[2], -mass * g[2],
                               rtol=0.05)
