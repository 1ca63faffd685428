"""Geometric alignment of received reference points into the ego frame (the paper's Eqs. 1, 4 and 5).

Also the ego's visible region (where unmatched sender points may be added) and the
class-default box sizes used when a method does not use sender sizes.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from refpts_env.config import check_range
from refpts_env.geometry import relative_transform, wrap_angle
from refpts_env.kernels import prepare_kernels
from refpts_env.types import ObjectClass, ObjectSet, Pose

if TYPE_CHECKING:
    from refpts_env.fusion.received import Message

_F64 = np.dtype(np.float64)

#: Typical length, width, height per :class:`ObjectClass` (nuScenes-like means), metres.
CLASS_DEFAULT_SIZE: np.ndarray = np.array(
    [
        [4.6, 1.9, 1.7],  # car
        [7.0, 2.5, 2.9],  # truck
        [11.0, 2.9, 3.4],  # bus
        [12.0, 2.9, 3.9],  # trailer
        [2.1, 0.8, 1.5],  # motorcycle
        [1.8, 0.6, 1.3],  # bicycle
        [0.7, 0.7, 1.8],  # pedestrian
    ]
)
CLASS_DEFAULT_SIZE.setflags(write=False)
N_CLASSES = len(ObjectClass)


@functools.cache
def deg2rad(deg: float) -> float:
    """``np.deg2rad(deg)`` as a float (a configuration constant: computed once per value)."""
    return float(np.deg2rad(deg))


def default_size(cls: np.ndarray) -> np.ndarray:
    """(N, 3) class-default sizes for valid class codes ``cls`` (N,)."""
    return CLASS_DEFAULT_SIZE.take(np.asarray(cls, dtype=np.int64), axis=0)  # (rows by take: fast)


@dataclass(frozen=True)
class VisibleRegion:
    """The ego detector's field of view: a sector of radius ``range_m`` around the mount direction.

    Attributes:
        range_m: detection range, metres.
        fov_deg: full opening angle in degrees (360 = all around).
        mount_yaw_deg: sensor direction relative to the vehicle's forward axis, degrees CCW.
    """

    range_m: float = 100.0
    fov_deg: float = 360.0
    mount_yaw_deg: float = 0.0

    def __post_init__(self) -> None:
        check_range("visible_region.range_m", self.range_m, 0.0, 2000.0, lo_open=True)
        check_range("visible_region.fov_deg", self.fov_deg, 0.0, 360.0, lo_open=True)
        check_range("visible_region.mount_yaw_deg", self.mount_yaw_deg, -360.0, 360.0)

    def contains(self, xy_local: np.ndarray) -> np.ndarray:
        """(N,) bool: which ego-frame points (N, 2) lie inside the region (boundary included)."""
        xy = np.asarray(xy_local, dtype=np.float64).reshape(-1, 2)
        return self.contains_ranged(xy, np.hypot(xy[:, 0], xy[:, 1]))

    def contains_ranged(self, xy: np.ndarray, rng: np.ndarray) -> np.ndarray:
        """:meth:`contains` of float64 points (N, 2) whose ranges ``np.hypot(x, y)`` the caller has already."""
        if self.fov_deg >= 360.0:
            return rng <= self.range_m
        theta = np.arctan2(xy[:, 1], xy[:, 0])
        inside = self._inside_compiled(theta, rng)
        if inside is not None:
            return inside
        inside = rng <= self.range_m
        bearing = wrap_angle(theta - np.deg2rad(self.mount_yaw_deg))
        inside &= np.abs(bearing) <= 0.5 * np.deg2rad(self.fov_deg)
        return inside

    def _inside_compiled(self, theta: np.ndarray, rng: np.ndarray) -> np.ndarray | None:
        """:meth:`contains_ranged`'s mask from the bearings ``theta`` in one compiled pass (range, wrap and both
        comparisons: ``_prepare_kernels.in_region``); None where the numpy path decides (no numba, ranges that
        are not a float64 array of the bearings' shape, a wrap for ``np.mod``)."""
        kernels = prepare_kernels()
        if kernels is None or type(rng) is not np.ndarray or rng.dtype != _F64 or rng.shape != theta.shape:
            return None
        if theta.dtype != _F64:
            return None
        inside = np.empty(theta.shape[0], bool)
        mount, half = deg2rad(self.mount_yaw_deg), 0.5 * deg2rad(self.fov_deg)  # (the numpy path's values)
        if kernels.in_region(theta, rng, float(self.range_m), mount, half, inside):
            return inside
        return None


def align_points(
    pts: ObjectSet,
    sid: np.ndarray,
    counts: np.ndarray,
    msgs: list[Message],
    ego_pose: Pose,
    now: float,
    use_vel: np.ndarray,
    use_size: np.ndarray,
    compensate_delay: bool,
) -> ObjectSet:
    """Points of several senders' messages, from each sender's frame into the ego frame (Eqs. 1, 4, 5).

    Uses the relative transform of the two *believed* poses. Positions follow Eq. 1
    (``p_E = R p_S + t``; z shifted by the pose heights), velocities Eq. 4 (``v_E = R v_S``), sizes are
    attached unchanged (Eq. 5) and yaw gets the heading offset (wrapped). A point's ``age`` becomes its
    lag: the message's age plus its own. With a velocity used and ``compensate_delay`` it is propagated
    by ``v_E * age`` to the present (no lag left); without, it stays where it was measured. Unused
    velocities are zero; unused sizes are class defaults, with yaw 0. Only the rotations are per
    sender; everything else is computed for all rows at once.

    Args:
        pts: the points, message by message, each in its sender's frame.
        sid: (N,) the message of each row (non-decreasing); counts: ``bincount(sid)`` over the messages.
        msgs: the messages (their poses, times and senders are used).
        ego_pose: the ego's pose as it believes it.
        now: current time, seconds.
        use_vel, use_size: (len(msgs),) bool: the message's velocities / sizes are used.
        compensate_delay: propagate points with a used velocity to the present.

    Returns:
        The points in the ego frame, ``source`` set to their sender; ``score``, ``cls``, ``gt_id`` pass through.
    """
    ends = counts.cumsum()
    n = len(pts)
    xy = np.empty((n, 2))
    vel = np.zeros((n, 2))
    dyaw = np.zeros(len(msgs))
    for k in counts.nonzero()[0].tolist():
        a, b = int(ends[k] - counts[k]), int(ends[k])
        rot, t, dyaw[k] = relative_transform(msgs[k].pose, ego_pose)
        # p_E = R p_S + t (Eq. 1), v_E = R v_S (Eq. 4), written out: through BLAS the rounding would
        # depend on the CPU's kernel (fused multiply-adds or not); elementwise it is the same everywhere.
        (r00, r01), (r10, r11) = rot.tolist()
        px, py = pts.pos[a:b, 0], pts.pos[a:b, 1]
        xy[a:b, 0] = px * r00 + py * r01 + t[0]
        xy[a:b, 1] = px * r10 + py * r11 + t[1]
        if use_vel[k]:
            vx, vy = pts.vel[a:b, 0], pts.vel[a:b, 1]
            vel[a:b, 0] = vx * r00 + vy * r01
            vel[a:b, 1] = vx * r10 + vy * r11
    lag = np.array([now - m.measured_at for m in msgs])[sid]
    age = lag + np.maximum(pts.age, 0.0)
    if compensate_delay and use_vel.any():
        # Propagated to the present by velocity x age: no lag left.
        if use_vel.all():
            xy += vel * age[:, None]
            age = np.zeros(n)
        else:
            moved = use_vel[sid]
            xy = np.where(moved[:, None], xy + vel * age[:, None], xy)
            age = np.where(moved, 0.0, age)
    z = pts.pos[:, 2] + np.array([m.pose.z - ego_pose.z for m in msgs])[sid]
    if use_size.all():
        size = pts.size if pts.size is not msgs[0].objects.size else pts.size.copy()  # never the caller's array
        yaw = wrap_angle(pts.yaw + dyaw[sid])
    elif not use_size.any():
        size = default_size(pts.cls)
        yaw = np.zeros(n)
    else:
        sized = use_size[sid]
        size = np.where(sized[:, None], pts.size, default_size(pts.cls))
        yaw = np.where(sized, wrap_angle(pts.yaw + dyaw[sid]), 0.0)
    pos = np.empty((n, 3))  # np.column_stack([xy, z]) without its Python overhead
    pos[:, :2] = xy
    pos[:, 2] = z
    source = np.array([m.sender for m in msgs], np.int16)[sid]
    return pts.updated(pos=pos, vel=vel, size=size, yaw=yaw, age=age, source=source)
