"""The control benchmark's timings (``thimble-host bench control``, host.cli.bench): one
``TeamController.step`` on random but physically sensible observations, one
``ReferenceIntegrator.step``, and one 1 kHz tick on the MuJoCo team. Medians [µs]; the
machine is shared, so the CLI reports same-run ratios beside them."""

from __future__ import annotations

import time

import numpy as np

from host.controller import quaternion as quat
from host.controller.team_controller import Gains, TeamController
from host.controller.tick import ControlTick
from host.session.teams import open_team, team_config
from host.team.interface import TeamObservation

__all__ = ["random_observation", "time_control", "time_reference", "time_ticks"]


def random_observation(n: int, rng: np.random.Generator, t: float = 0.0) -> TeamObservation:
    """A physically sensible random team state: N arms around a 0.3 m object at 0.6 m height,
    pads facing the centre, Jacobians of LWR-like size (links ~0.4 m), SPD joint inertias."""
    ang = 2 * np.pi * np.arange(n) / n
    p = np.stack([0.15 * np.cos(ang), 0.15 * np.sin(ang), np.full(n, 0.6)], axis=1)
    p += rng.normal(scale=0.002, size=p.shape)
    q_ee = quat.from_rotvec(np.stack([np.zeros(n), np.full(n, np.pi / 2), ang], axis=1)
                            + rng.normal(scale=0.01, size=(n, 3)))
    J = np.zeros((n, 6, 7))
    Mq = np.zeros((n, 7, 7))
    for i in range(n):
        while True:
            Ji = np.vstack([rng.normal(scale=0.4, size=(3, 7)), rng.normal(scale=0.8, size=(3, 7))])
            if np.linalg.svd(Ji, compute_uv=False)[-1] > 0.05:
                break
        J[i] = Ji
        a = rng.normal(scale=0.3, size=(7, 7))
        Mq[i] = a @ a.T + np.diag([2.0, 2.0, 1.0, 0.8, 0.3, 0.2, 0.05])
    dq = rng.normal(scale=0.05, size=(n, 7))
    v = np.einsum("nij,nj->ni", J, dq)
    bias = rng.normal(scale=5.0, size=(n, 7))
    h_m = rng.normal(scale=1.0, size=(n, 6))
    return TeamObservation(t=t, q=rng.normal(scale=0.5, size=(n, 7)), dq=dq, p=p,
                           quat=quat.normalize(q_ee), v=v, J=J, Mq=Mq, bias=bias, h_m=h_m)


def time_control(n: int, steps: int, rng: np.random.Generator) -> tuple[float, float]:
    ctl = TeamController(n, Gains())
    obs = random_observation(n, rng)
    ref = ctl.latch(obs)
    # a handful of distinct observations, cycled (no allocation in the timed loop)
    pool = []
    for k in range(8):
        o = random_observation(n, np.random.default_rng(k + 17 * n), t=0.0)
        o.p, o.quat = obs.p + rng.normal(scale=1e-3, size=obs.p.shape), obs.quat
        pool.append(o)
    t_sim = 0.0
    for k in range(200):  # warm-up
        t_sim += 1e-3
        o = pool[k % 8]
        o.t = t_sim
        ctl.step(o, ref)
    lean = np.empty(steps)
    full = np.empty(steps)
    clock = time.perf_counter
    for k in range(steps):
        t_sim += 1e-3
        o = pool[k % 8]
        o.t = t_sim
        t0 = clock()
        out = ctl.step(o, ref)
        t1 = clock()
        _ = (out.h_c, out.h_r_m, out.energy)
        t2 = clock()
        lean[k] = t1 - t0
        full[k] = t2 - t0
    return float(np.median(lean) * 1e6), float(np.median(full) * 1e6)


def time_reference(n: int, steps: int, rng: np.random.Generator) -> float:
    """Median of ``ReferenceIntegrator.step(dt, v_c_d, v_r_d)`` [µs] (a new command per step,
    a turning object so that the relative positions are carried)."""
    ctl = TeamController(n, Gains())
    integ = ctl.integrator(ctl.latch(random_observation(n, rng)))
    v_c = np.array([0.01, -0.02, 0.005, 0.05, -0.1, 0.2])
    v_r = np.zeros((n - 1, 6))
    v_r[:, :3] = rng.normal(scale=0.01, size=(n - 1, 3))
    dts = np.empty(steps)
    clock = time.perf_counter
    for k in range(100 + steps):
        t0 = clock()
        integ.step(1e-3, v_c, v_r)
        t1 = clock()
        if k >= 100:
            dts[k - 100] = t1 - t0
    return float(np.median(dts) * 1e6)


def time_ticks(n: int, ticks: int) -> tuple[float | None, float | None, str | None]:
    """Median of one 1 kHz tick on the MuJoCo team [µs] (the one control tick of
    ``host.controller.tick``: law, torques, physics, the next observation), its real-time
    factor (1 ms / tick), or (None, None, why) where the team cannot be built."""
    try:
        from sim.team.mujoco_team import SensorNoise  # deferred: MuJoCo, for this figure only
    except ImportError as exc:
        return None, None, f"sim.team not importable: {exc}"
    try:
        team = open_team("mujoco", team_config("mujoco", n, noise=SensorNoise.off()))
    except Exception as exc:  # noqa: BLE001 - reported in the figures' notes, not hidden
        return None, None, f"the MuJoCo team (N = {n}) failed: {type(exc).__name__}: {exc}"
    try:
        ctl = TeamController(n, Gains())
        obs = team.observe()
        tick = ControlTick(team, ctl, ctl.integrator(ctl.latch(obs)), obs)
        clock = time.perf_counter
        dts = np.empty(ticks)
        for k in range(50 + ticks):
            t0 = clock()
            tick.step()
            if k >= 50:
                dts[k - 50] = clock() - t0
        med = float(np.median(dts) * 1e6)
        return med, float(team.dt * 1e6 / med), None
    finally:
        team.close()
