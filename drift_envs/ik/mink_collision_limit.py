"""Collision avoidance for the mink backend, on mink's public ``Limit`` interface.

Written against MuJoCo's distance query and Jacobians only (no mink internals), so a mink
release that reorganises its own collision limit cannot change or break ours.
"""

from __future__ import annotations

from collections.abc import Sequence

import mink
import mujoco
import numpy as np

# Fewer pairs than this are all measured every step, without the broad phase.
BROAD_PHASE_MIN_PAIRS = 16


class CollisionLimit(mink.Limit):
    """Keep geom pairs apart: a bound on the QP's displacement along each pair's normal.

    For each pair closer than ``detection_distance`` the displacement that brings the two
    geoms towards each other is bounded by ``gain * (d - minimum_distance)``. This is a
    displacement, like the QP's other constraints (mink 1.3's own collision limit divides it
    by dt, which at a 20 ms control step let one step close 40 times the gap), and below
    ``minimum_distance`` it turns negative and pushes the pair apart, so the second-order creep
    of sliding contacts (closest points switching between boxes and capsules) cannot build up.
    Only pairs within range become QP rows. With ``push_back = False`` the bound is clipped at
    zero (never approach, never push): always feasible, the fallback when pushing apart and
    the other limits cannot all be met in one step.

    A broad phase skips pairs that cannot be within range: bounding spheres (MuJoCo's
    ``geom_rbound``) farther apart than the detection distance, or a geom whose bounding
    sphere lies that far above a plane. It only drops pairs that would give no row, and runs
    only for :data:`BROAD_PHASE_MIN_PAIRS` pairs or more: for fewer, its array operations
    cost more than the distance queries they save (measured: 15 arm-floor pairs, about 1.3x).

    Args:
        model: the robot model.
        pairs: geom id pairs (:func:`drift_envs.ik.collisions.group_pairs`).
        minimum_distance: the gap (m) each pair keeps.
        detection_distance: pairs farther apart than this (m) give no row.
        gain: the share of the gap above the minimum one step may close, in (0, 1].
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        pairs: Sequence[tuple[int, int]],
        minimum_distance: float,
        detection_distance: float,
        gain: float = 0.85,
    ):
        if not 0.0 < gain <= 1.0:
            raise mink.LimitDefinitionError(f"gain must be in (0, 1], got {gain}")
        self.model = model
        self.pairs = np.array(pairs, dtype=int).reshape(-1, 2)
        self.minimum_distance = float(minimum_distance)
        self.detection_distance = float(detection_distance)
        self.gain = float(gain)
        self.push_back = True
        self._fromto = np.zeros(6)
        self._jac1 = np.zeros((3, model.nv))
        self._jac2 = np.zeros((3, model.nv))
        self._pair_list = [(int(a), int(b)) for a, b in self.pairs]
        self._all = np.arange(len(self._pair_list))
        self._broad_phase = len(self._pair_list) >= BROAD_PHASE_MIN_PAIRS
        # Broad phase: pairs of bounded geoms (culled by bounding spheres), plane-geom pairs
        # (culled by the other geom's height over the plane), and the rest (never culled).
        rbound, g1, g2 = model.geom_rbound, self.pairs[:, 0], self.pairs[:, 1]
        is_plane = model.geom_type == mujoco.mjtGeom.mjGEOM_PLANE
        bounded = (rbound[g1] > 0) & (rbound[g2] > 0)
        plane_first = is_plane[g1] & (rbound[g2] > 0)
        plane_second = is_plane[g2] & (rbound[g1] > 0)
        on_plane = (plane_first | plane_second) & ~bounded
        self._always = np.flatnonzero(~bounded & ~on_plane)
        self._spheres = np.flatnonzero(bounded)
        self._sphere_a, self._sphere_b = g1[self._spheres], g2[self._spheres]
        self._sphere_reach = rbound[self._sphere_a] + rbound[self._sphere_b]
        self._planes = np.flatnonzero(on_plane)
        first = plane_first[self._planes]
        self._plane = np.where(first, g1[self._planes], g2[self._planes])
        self._other = np.where(first, g2[self._planes], g1[self._planes])
        self._other_reach = rbound[self._other]

    def candidates(self, data: mujoco.MjData) -> np.ndarray:
        """Indices of the pairs the broad phase cannot rule out."""
        if not self._broad_phase:
            return self._all
        far = self.detection_distance
        xpos = data.geom_xpos
        found = [self._always]
        if self._spheres.size:
            gap = xpos[self._sphere_a] - xpos[self._sphere_b]
            reach = self._sphere_reach + far
            found.append(self._spheres[np.einsum("ij,ij->i", gap, gap) <= reach * reach])
        if self._planes.size:
            normals = data.geom_xmat[self._plane][:, [2, 5, 8]]  # each plane's z axis
            height = np.einsum("ij,ij->i", normals, xpos[self._other] - xpos[self._plane])
            found.append(self._planes[height <= far + self._other_reach])
        return np.concatenate(found)

    def compute_qp_inequalities(
        self, configuration: mink.Configuration, dt: float
    ) -> mink.Constraint:
        del dt  # a bound on the displacement, see the class docstring
        model, data = self.model, configuration.data
        far = self.detection_distance
        rows, bounds = [], []
        for index in self.candidates(data):
            geom1, geom2 = self._pair_list[index]
            dist = mujoco.mj_geomDistance(model, data, geom1, geom2, far, self._fromto)
            if dist >= far - 1e-12:
                continue
            row = self._normal_jacobian(data, geom1, geom2)
            rows.append(-row if dist >= 0 else row)  # the normal flips inside a penetration
            bound = self.gain * (dist - self.minimum_distance)
            bounds.append(bound if self.push_back else max(bound, 0.0))
        if not rows:
            return mink.Constraint()
        return mink.Constraint(G=np.array(rows), h=np.array(bounds))

    def _normal_jacobian(self, data: mujoco.MjData, geom1: int, geom2: int) -> np.ndarray:
        """d(distance)/dq along the line between the closest points (``self._fromto``), from
        the Jacobians of the two points on their bodies."""
        model, fromto = self.model, self._fromto
        normal = fromto[3:] - fromto[:3]
        mujoco.mju_normalize3(normal)
        mujoco.mj_jac(model, data, self._jac2, None, fromto[3:], model.geom_bodyid[geom2])
        mujoco.mj_jac(model, data, self._jac1, None, fromto[:3], model.geom_bodyid[geom1])
        return normal @ (self._jac2 - self._jac1)
