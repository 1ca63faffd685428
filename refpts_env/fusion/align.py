"""Geometric alignment of reference points between frames (the paper's Eqs. 1, 4 and 5).

Also the ego's visible region (where unmatched sender points may be added) and the
class-default box sizes used when a method does not use sender sizes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from refpts_env.config import check_range
from refpts_env.geometry import relative_transform, wrap_angle
from refpts_env.types import ObjectClass, ObjectSet, Pose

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
        inside = np.hypot(xy[:, 0], xy[:, 1]) <= self.range_m
        if self.fov_deg < 360.0:
            bearing = wrap_angle(np.arctan2(xy[:, 1], xy[:, 0]) - np.deg2rad(self.mount_yaw_deg))
            inside &= np.abs(bearing) <= 0.5 * np.deg2rad(self.fov_deg)
        return inside


def align_to_ego(
    objects: ObjectSet,
    sender_pose: Pose,
    ego_pose: Pose,
    *,
    use_vel: bool,
    use_size: bool,
    age: np.ndarray | float = 0.0,
    compensate_delay: bool = True,
) -> ObjectSet:
    """Transform sender-frame points into the ego frame using both believed poses.

    Positions follow Eq. 1 (``p_E = R p_S + t``; z shifted by the pose heights), velocities Eq. 4
    (``v_E = R v_S``), sizes are attached unchanged (Eq. 5) and yaw gets the heading offset. With
    ``use_vel`` and ``compensate_delay`` the points are propagated by ``v_E * age`` to the present;
    without velocity they stay where they were measured. Unused velocities are zeroed; unused sizes
    are replaced by class defaults and unused yaw by 0.

    Args:
        objects: points in the sender's local frame (x forward, y left).
        sender_pose: the sender's pose as the sender believed it (message header).
        ego_pose: the ego's pose as the ego believes it.
        use_vel: velocity was sent and the method uses it.
        use_size: size (and yaw) was sent and the method uses it.
        age: (N,) or scalar seconds since measurement, stored in the output's ``age`` (the lag left:
            0 once compensated by velocity).
        compensate_delay: propagate by velocity x age (only with ``use_vel``).

    Returns:
        The points in the ego frame; ``gt_id``, ``source``, ``cls``, ``score`` and ``query`` pass through.
    """
    n = len(objects)
    r, t, dyaw = relative_transform(sender_pose, ego_pose)
    age_arr = np.broadcast_to(np.asarray(age, dtype=np.float64), (n,)).copy()
    xy = objects.pos[:, :2] @ r.T + t
    if use_vel:
        vel = objects.vel @ r.T
        if compensate_delay:
            xy = xy + vel * age_arr[:, None]
            age_arr = np.zeros(n)  # now describes the present: no lag left
    else:
        vel = np.zeros((n, 2))
    z = objects.pos[:, 2] + (sender_pose.z - ego_pose.z)
    if use_size:
        size = objects.size.copy()
        yaw = wrap_angle(objects.yaw + dyaw)
    else:
        size = default_size(objects.cls)
        yaw = np.zeros(n)
    return objects.updated(pos=np.column_stack([xy, z]), vel=vel, size=size, yaw=yaw, age=age_arr)
