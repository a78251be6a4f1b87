"""MujocoTeam: the N-arm MuJoCo scene behind ``host.team.interface.RobotTeam``.

One control period (1 kHz by default) is a whole number of physics steps; any other period is
refused, as dm_control does. Stepping keeps the invariant "``mj_step1`` has run at the current
state", so that :meth:`MujocoTeam.observe` reads positions, Jacobians, the inertia and the bias
torques consistent with ``qpos``/``qvel`` without an extra ``mj_forward``; the wrist F/T reading
is the one computed during the last physics step (a sensor sampled once per step).

Contact forces (evaluation only) are taken right after each physics step's constraint solve
(``mj_step2``), while the contact list and ``efc_force`` still belong to the same solve: after
the next ``mj_step1`` the contact list is new and ``efc_force`` is not yet solved for it. They
are averaged over the control period's physics steps, so that the object's momentum balance
over one control period holds with them: m Δv = (Σ contact forces + m g) · dt.

The controller sees only the arms: joint states, end-effector poses and twists, Jacobians,
joint-space inertia and bias torques, and the measured wrenches h_i^m. The object's pose,
velocity and contacts are offered for evaluation only (:meth:`object_pose`,
:meth:`object_velocity`, :meth:`pad_contact_forces`); the controller must not use them.

Measured wrench h_i^m (paper eq. (1)): the wrench exerted ON end effector i BY the environment,
[force; torque] in the world frame, torque taken about the end-effector point p_i (the pad tip).
It is computed from the wrist force/torque sensor (MuJoCo ``force``/``torque`` sensors on the
``ft`` site between flange and pad), with the pad's own weight compensated (a tool tare, as on a
real F/T sensor), plus per-arm constant bias and white Gaussian noise (seeded).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import mujoco
import numpy as np

from host.team.interface import TeamLimits, TeamObservation
from sim.team.errors import StepError
from sim.team.lwr import TORQUE_LIMITS
from sim.team.scene import Scene, SceneConfig, build_scene

log = logging.getLogger(__name__)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a × b for (N, 3) arrays (np.cross costs ~50 µs per call here)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


@dataclass(frozen=True)
class SensorNoise:
    """Wrist F/T sensor imperfections (1σ of white noise, and a constant bias)."""

    force_std: float = 0.1  # [N]
    torque_std: float = 0.005  # [N·m]
    force_bias: float = 0.05  # 1σ of each arm's constant force bias [N]
    torque_bias: float = 0.002  # 1σ of each arm's constant torque bias [N·m]

    @classmethod
    def off(cls) -> SensorNoise:
        return cls(0.0, 0.0, 0.0, 0.0)


class MujocoTeam:
    """N simulated LWR arms around one object; implements ``RobotTeam``.

    Args:
        scene: a built scene, or None to build ``SceneConfig(n_robots=...)``.
        control_dt: control period [s]; must be a whole multiple of the physics timestep.
        noise: wrist sensor noise and bias; ``SensorNoise.off()`` for exact readings.
        seed: seed of the noise and bias generator (reset() re-seeds it).
    """

    def __init__(
        self,
        scene: Scene | None = None,
        *,
        n_robots: int = 2,
        control_dt: float = 1e-3,
        noise: SensorNoise | None = None,
        seed: int = 0,
    ) -> None:
        self.scene = scene or build_scene(SceneConfig(n_robots=n_robots))
        self.model = self.scene.model
        self.data = mujoco.MjData(self.model)
        ts = float(self.model.opt.timestep)
        ratio = control_dt / ts
        n_sub = round(ratio)
        if n_sub < 1 or abs(ratio - n_sub) > 1e-9 * max(1.0, ratio):
            raise StepError(
                f"control_dt={control_dt} s with physics timestep {ts} s: allowed a whole "
                f"multiple of the timestep (ratio {ratio:.6g})"
            )
        self.n_substeps = n_sub
        self.dt = n_sub * ts
        self.n_robots = self.scene.n_robots
        self.noise = noise if noise is not None else SensorNoise()
        self.seed = seed
        m = self.model
        self._dof = np.zeros((self.n_robots, 7), dtype=int)
        self._qadr = np.zeros((self.n_robots, 7), dtype=int)
        self._act = np.zeros((self.n_robots, 7), dtype=int)
        self._ee = np.zeros(self.n_robots, dtype=int)
        self._ft_site = np.zeros(self.n_robots, dtype=int)
        self._pad_body = np.zeros(self.n_robots, dtype=int)
        self._pad_geom = np.zeros(self.n_robots, dtype=int)
        self._f_adr = np.zeros(self.n_robots, dtype=int)
        self._t_adr = np.zeros(self.n_robots, dtype=int)
        for i, pre in enumerate(self.scene.prefixes):
            for k in range(7):
                j = m.joint(f"{pre}A{k + 1}").id
                self._dof[i, k] = m.jnt_dofadr[j]
                self._qadr[i, k] = m.jnt_qposadr[j]
                self._act[i, k] = m.actuator(f"{pre}tau{k + 1}").id
            self._ee[i] = m.site(f"{pre}ee").id
            self._ft_site[i] = m.site(f"{pre}ft").id
            self._pad_body[i] = m.body(f"{pre}pad_body").id
            self._pad_geom[i] = m.geom(f"{pre}pad").id
            self._f_adr[i] = m.sensor_adr[m.sensor(f"{pre}ft_force").id]
            self._t_adr[i] = m.sensor_adr[m.sensor(f"{pre}ft_torque").id]
        self._tau_max = np.tile(np.asarray(TORQUE_LIMITS), (self.n_robots, 1))  # (N, 7)
        self._obj_body = m.body("object").id
        self._obj_geom = m.geom("object").id
        self._key = m.key("home").id
        self._pad_of_geom = np.full(m.ngeom, -1, dtype=int)  # geom id → arm index (pads)
        self._pad_of_geom[self._pad_geom] = np.arange(self.n_robots)
        self._support = np.array([m.geom("table").id, m.geom("floor").id])
        self._is_support = np.zeros(m.ngeom, dtype=bool)
        self._is_support[self._support] = True
        self._pad_weight = np.outer(m.body_subtreemass[self._pad_body], m.opt.gravity)  # (N, 3)
        self._f_idx = self._f_adr[:, None] + np.arange(3)  # (N, 3) into sensordata
        self._t_idx = self._t_adr[:, None] + np.arange(3)
        self._blk_r = self._dof[:, :, None]  # (N, 7, 1) rows of each arm's M block
        self._blk_c = self._dof[:, None, :]  # (N, 1, 7)
        self._jacp = np.zeros((3, m.nv))
        self._jacr = np.zeros((3, m.nv))
        # observe_arrays: every arm's full site Jacobian (N, 6, nv), each arm's rows written in
        # place by mj_jacSite, its 7 columns then gathered for all arms in one indexing
        self._jac_all = np.zeros((self.n_robots, 6, m.nv))
        self._jac_rows = (np.arange(self.n_robots)[:, None, None], np.arange(6)[None, :, None],
                          self._dof[:, None, :])
        self._ee_ids = [int(e) for e in self._ee]
        self._M = np.zeros((m.nv, m.nv))
        self.clip_count = 0
        if int(m.opt.cone) != int(mujoco.mjtCone.mjCONE_ELLIPTIC):
            raise StepError("MujocoTeam: the scene must use elliptic friction cones (its "
                            "contact-force rows are then the contact-frame forces)")
        self.reset()

    # ------------------------------------------------------------------ lifecycle
    def reset(self, seed: int | None = None) -> None:
        """Back to the home keyframe at t = 0, zero torques, noise generator re-seeded."""
        if seed is not None:
            self.seed = seed
        mujoco.mj_resetDataKeyframe(self.model, self.data, self._key)
        self.data.ctrl[:] = 0.0
        mujoco.mj_forward(self.model, self.data)
        self._rng = np.random.default_rng(self.seed)
        nz = self.noise
        self._bias = np.hstack([
            self._rng.normal(0.0, nz.force_bias, (self.n_robots, 3)),
            self._rng.normal(0.0, nz.torque_bias, (self.n_robots, 3)),
        ])  # (N, 6)
        self._std = np.array([nz.force_std] * 3 + [nz.torque_std] * 3)  # (6,)
        self._noisy = bool(np.any(self._std > 0))
        self.clip_count = 0
        # mj_forward solved the constraints of the current contacts: forces consistent now
        self._snaps = [self._snapshot()]
        self._forces_done = False

    # ------------------------------------------------------------------ RobotTeam
    def observe(self) -> TeamObservation:
        """The team's state now (world frame, SI); see ``TeamObservation``."""
        return TeamObservation(**self.observe_arrays())  # type: ignore[arg-type]  # keys = fields

    def observe_arrays(self) -> dict[str, np.ndarray | float]:
        """The fields of ``TeamObservation`` as a dict of arrays."""
        m, d, n = self.model, self.data, self.n_robots
        q = d.qpos[self._qadr]  # (N, 7) (fancy indexing copies)
        dq = d.qvel[self._dof]  # (N, 7)
        mujoco.mj_fullM(m, d, self._M)
        quat = np.empty((n, 4))
        jac, xmat = self._jac_all, d.site_xmat
        for i, site in enumerate(self._ee_ids):
            mujoco.mj_jacSite(m, d, jac[i, :3], jac[i, 3:], site)
            mujoco.mju_mat2Quat(quat[i], xmat[site])
        J = jac[self._jac_rows]  # (N, 6, 7): each arm's own joints' columns (a copy)
        Mq = self._M[self._blk_r, self._blk_c]  # (N, 7, 7)
        v = np.einsum("nij,nj->ni", J, dq)  # (N, 6)
        bias = d.qfrc_bias[self._dof]  # (N, 7)
        h_m = self.true_wrench() + self._bias
        if self._noisy:
            h_m += self._rng.standard_normal((n, 6)) * self._std
        return dict(t=float(d.time), q=q, dq=dq, p=d.site_xpos[self._ee], quat=quat, v=v, J=J,
                    Mq=Mq, bias=bias, h_m=h_m)

    def apply(self, tau: np.ndarray) -> None:
        """Joint torques (N, 7) [N·m] for the next control period, clipped to the limits."""
        tau = np.asarray(tau, dtype=float)
        if tau.shape != (self.n_robots, 7):
            raise StepError(f"tau shape {tau.shape}: allowed ({self.n_robots}, 7)")
        if not np.all(np.isfinite(tau)):
            raise StepError("tau contains NaN or infinity: allowed finite torques only")
        clipped = np.clip(tau, -self._tau_max, self._tau_max)
        if np.any(clipped != tau):
            if self.clip_count == 0:
                log.warning("joint torques clipped to the LWR limits (max |tau| %.1f N·m)",
                            float(np.max(np.abs(tau))))
            self.clip_count += 1
        self.data.ctrl[self._act.ravel()] = clipped.ravel()

    def limits(self) -> TeamLimits:
        """The LWR's torque limits and each arm's joint ranges (from the model)."""
        m = self.model
        rng = np.array([[m.jnt_range[m.joint(f"{pre}A{k + 1}").id] for k in range(7)]
                        for pre in self.scene.prefixes])  # (N, 7, 2) [rad]
        return TeamLimits(tau_max=self._tau_max.copy(), q_min=rng[:, :, 0].copy(),
                          q_max=rng[:, :, 1].copy())

    def step(self) -> None:
        """Advance one control period (``n_substeps`` physics steps)."""
        m, d = self.model, self.data
        snaps = []
        for _ in range(self.n_substeps):
            mujoco.mj_step2(m, d)
            # the contacts and efc_force of the solve that just advanced the state, kept raw
            # (cheap copies); the forces are computed only when asked for (evaluation only)
            snaps.append(self._snapshot())
            mujoco.mj_step1(m, d)
        self._snaps = snaps
        self._forces_done = False

    def _snapshot(self) -> tuple | None:
        d = self.data
        if d.ncon == 0:
            return None
        con = d.contact
        return (con.geom.copy(), con.efc_address.copy(), con.dim.copy(), con.frame.copy(),
                d.efc_force.copy())

    def _forces(self) -> None:
        """Average the per-physics-step contact forces of the last control period."""
        if self._forces_done:
            return
        pad_f = np.zeros((self.n_robots, 4))
        sup_f = np.zeros(3)
        for snap in self._snaps:
            if snap is not None:
                pf, sf = self._object_contact_forces(snap)
                pad_f += pf
                sup_f += sf
        n = max(1, len(self._snaps))
        self._pad_f, self._support_f = pad_f / n, sup_f / n
        self._forces_done = True

    def _object_contact_forces(self, snap: tuple) -> tuple[np.ndarray, np.ndarray]:
        """Forces ON the object of the contacts of one constraint solve (a :meth:`_snapshot`
        taken while ``data.contact`` and ``efc_force`` belonged to the same solve): per pad
        (N, 4) (world force [N] and the contact-normal force [N] in column 3) and from the
        table and floor together (3,) [N, world]. (Written for a few contacts: plain loops
        over the object's contacts cost less than numpy's per-call overhead here.)"""
        pad = np.zeros((self.n_robots, 4))
        sup = np.zeros(3)
        g, adr, dim, frame, efc = snap
        obj = self._obj_geom
        hit = np.flatnonzero((g[:, 0] == obj) | (g[:, 1] == obj))
        if hit.size == 0:
            return pad, sup
        pad_of, is_sup = self._pad_of_geom, self._is_support
        for i in hit.tolist():
            a = int(adr[i])
            if a < 0:
                continue
            g0, g1 = int(g[i, 0]), int(g[i, 1])
            other, sign = (g1, -1.0) if g0 == obj else (g0, 1.0)
            fn = float(efc[a])  # elliptic cones: the rows are the contact-frame forces
            if dim[i] >= 3:
                f1, f2 = float(efc[a + 1]), float(efc[a + 2])
            else:
                f1 = f2 = 0.0
            fr = frame[i]  # rows: normal (geom1 → geom2), tangent 1, tangent 2
            fw = sign * (fn * fr[0:3] + f1 * fr[3:6] + f2 * fr[6:9])  # force on the object
            k = int(pad_of[other])
            if k >= 0:
                pad[k, :3] += fw
                pad[k, 3] += fn
            elif is_sup[other]:
                sup += fw
        return pad, sup

    # ------------------------------------------------------------------ evaluation only
    def true_wrench(self) -> np.ndarray:
        """Noise-free h^m (N, 6): wrench ON each pad BY the environment, world frame, about p_i.

        From the wrist sensor: MuJoCo's force/torque sensors give the wrench that the flange
        (parent) exerts on the pad body (child), in the site frame, torque about the site. The
        pad's quasi-static balance, F_parent + F_env + m_pad g = 0, gives F_env; torques
        likewise about the site, then shifted to the pad tip p_i.
        """
        d = self.data
        R = d.site_xmat[self._ft_site].reshape(-1, 3, 3)  # (N, 3, 3) site → world
        f_par = np.einsum("nij,nj->ni", R, d.sensordata[self._f_idx])  # (N, 3)
        t_par = np.einsum("nij,nj->ni", R, d.sensordata[self._t_idx])  # (N, 3)
        s = d.site_xpos[self._ft_site]  # (N, 3)
        w = self._pad_weight  # (N, 3) pad weight m_pad g [N]
        f_env = -f_par - w
        t_env_s = -t_par - _cross(d.xipos[self._pad_body] - s, w)
        t_env_p = t_env_s + _cross(s - d.site_xpos[self._ee], f_env)
        return np.hstack([f_env, t_env_p])

    def object_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Object centre position (3,) [m] and orientation quaternion (4,) wxyz (world)."""
        return self.data.xpos[self._obj_body].copy(), self.data.xquat[self._obj_body].copy()

    def object_velocity(self) -> np.ndarray:
        """Object twist (6,) [linear m/s; angular rad/s] at its centre, world frame."""
        res = np.zeros(6)
        mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_BODY,
                                 self._obj_body, res, 0)
        return np.concatenate([res[3:], res[:3]])

    def pad_contact_forces(self) -> np.ndarray:
        """Normal force (N,) [N] that each pad pressed on the object during the last control
        period (0 without contact): the contact-normal force of the pad's contacts, taken
        after each physics step's solve and averaged over the period."""
        self._forces()
        return self._pad_f[:, 3].copy()

    def pad_contact_motion(self) -> tuple[np.ndarray, np.ndarray]:
        """How each pad moves over the object where they touch, now (evaluation only).

        For each pad's contact with the object: the velocity of the pad's material point at the
        contact point minus the object's (``mj_jac`` of both bodies at the contact), split into
        its part along the contact normal and the rest. Returns the sliding velocity (N, 3)
        [m/s, world] and the normal rate (N,) [m/s] (positive: the pad moves out of the
        object); zeros for a pad without contact, the mean for a pad with several contacts.
        A pad that sticks or rolls has no sliding velocity; a slipping one has the rate at
        which the object moves relative to it. Sampled once per control period, at the state
        the next observation reads.
        """
        m, d, n = self.model, self.data, self.n_robots
        slip = np.zeros((n, 3))
        rate = np.zeros(n)
        if d.ncon == 0:
            return slip, rate
        count = np.zeros(n)
        obj = self._obj_geom
        jp, jr = self._jacp, self._jacr
        jp2, jr2 = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        g = d.contact.geom
        for c in np.flatnonzero((g[:, 0] == obj) | (g[:, 1] == obj)).tolist():
            con = d.contact[c]
            other = int(con.geom[1] if con.geom[0] == obj else con.geom[0])
            k = int(self._pad_of_geom[other])
            if k < 0:
                continue
            mujoco.mj_jac(m, d, jp, jr, con.pos, self._pad_body[k])
            mujoco.mj_jac(m, d, jp2, jr2, con.pos, self._obj_body)
            v = (jp - jp2) @ d.qvel  # pad minus object at the contact point (world)
            nrm = con.frame[:3]  # from geom1 to geom2
            if int(con.geom[0]) == obj:  # make it point from the object to the pad
                nrm = -nrm
            vn = float(v @ nrm)
            slip[k] += v - vn * nrm
            rate[k] += vn
            count[k] += 1
        hit = count > 0
        slip[hit] /= count[hit, None]
        rate[hit] /= count[hit]
        return slip, rate

    def pad_contact_force_vectors(self) -> np.ndarray:
        """Force (N, 3) [N, world] each pad exerted on the object, last control period."""
        self._forces()
        return self._pad_f[:, :3].copy()

    def support_contact_force(self) -> np.ndarray:
        """Force (3,) [N, world] of the table and floor on the object, last control period."""
        self._forces()
        return self._support_f.copy()

    def object_on_support(self) -> bool:
        """True if the object touches the table or the floor."""
        d = self.data
        if d.ncon == 0:
            return False
        g = d.contact.geom
        obj, s0, s1 = self._obj_geom, self._support[0], self._support[1]
        a, b = g[:, 0], g[:, 1]
        return bool(np.any(((a == obj) & ((b == s0) | (b == s1)))
                           | ((b == obj) & ((a == s0) | (a == s1)))))

    def warnings(self) -> dict[str, int]:
        """MuJoCo warning counters that are non-zero (name → count)."""
        out = {}
        for k in range(int(mujoco.mjtWarning.mjNWARNING)):
            c = int(self.data.warning[k].number)
            if c:
                out[mujoco.mjtWarning(k).name] = c
        return out

    def close(self) -> None:
        """Nothing to release (kept for symmetry with real teams)."""

    def __enter__(self) -> MujocoTeam:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
