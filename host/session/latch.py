"""The grasp as the team holds it when the session starts: the reference latched, each pad's
inward normal, the fingertip-to-pad geometry the mappings scale by."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from host.controller import quaternion as quat
from host.controller.mappings import normals as outward_normals
from host.controller.reference import SubtaskReference
from host.controller.team_controller import TeamController
from host.team.interface import TeamObservation

__all__ = ["GraspLatch"]


@dataclass(frozen=True)
class GraspLatch:
    """What the session latches at its start (world frame, SI).

    Attributes:
        obs: the team's observation at the latch.
        ref: the subtask reference latched on it (``TeamController.latch``).
        normals: inward normals n̂_i, each pad's tool z at the latch     # (N, 3)
        p_latch: the pads' positions at the latch [m]                  # (N, 3)
        r_o: the pads' mean distance from their centroid [m] (s_d = r_o / r_vo, (30))
        n_out: outward normals from the centroid (the backward mapping's)  # (N, 3)
    """

    obs: TeamObservation
    ref: SubtaskReference
    normals: np.ndarray
    p_latch: np.ndarray
    r_o: float
    n_out: np.ndarray

    @classmethod
    def take(cls, obs: TeamObservation, controller: TeamController) -> GraspLatch:
        """Latch ``controller`` on ``obs`` and read the grasp's geometry off it."""
        ref = controller.latch(obs)
        R = quat.to_matrix(obs.quat)  # (N, 3, 3)
        p = np.array(obs.p, dtype=float)  # (N, 3)
        return cls(obs=obs, ref=ref, normals=R[:, :, 2].copy(), p_latch=p,
                   r_o=float(np.mean(np.linalg.norm(p - p.mean(axis=0), axis=1))),
                   n_out=outward_normals(p, p.mean(axis=0)))

    @property
    def n_robots(self) -> int:
        return int(self.p_latch.shape[0])
