"""Planar rigid transforms between the world frame and agent frames (vectorized).

The one set of frame transforms of the package: points (``world_to_local_xy``,
``local_to_world_xy``), vectors (``rotate_xy``), whole object sets (``objects_to_world``,
``objects_to_local``: position with height, velocity, wrapped yaw) and angle wrapping
(``wrap_angle``). Every stage converts frames through these functions.
"""

from __future__ import annotations

from types import ModuleType

import numpy as np

from refpts_env.kernels import geometry_kernels
from refpts_env.types import ObjectSet, Pose

_TWO_PI = 2.0 * np.pi
_F64 = np.dtype(np.float64)


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Wrap angles to (-pi, pi].

    Computes ``pi - mod(pi - a, 2 pi)``. For arrays whose ``b = pi - a`` lies in
    ``[-2 pi, 4 pi)`` (a sum of two wrapped angles always does) numpy's float ``mod`` (``fmod``,
    exact, then ``+ 2 pi`` for negative results) equals ``b + 2 pi``, ``b`` or ``b - 2 pi``
    (exact by Sterbenz), which is computed directly (compiled, with numba), bit for bit the same
    and several times faster than ``np.mod``'s scalar loop; other inputs take ``np.mod``. A Python or
    numpy float takes Python's float ``%``, which is numpy's ``mod`` (``fmod``, then ``+ 2 pi`` for a
    remainder of the other sign), and gives an ``np.float64`` as numpy does.
    """
    if isinstance(a, float):  # (np.float64 too) Python's float % is numpy's mod (fmod, then + 2 pi if negative)
        return np.float64(np.pi - (np.pi - a) % _TWO_PI)  # type: ignore[return-value]
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim and arr.size:
        kernels = geometry_kernels()
        if kernels is not None:
            flat = arr.reshape(-1)
            out = np.empty(flat.size)
            if kernels.wrap(flat, out):
                return out.reshape(arr.shape)
    b = np.pi - arr
    if arr.ndim == 0 or b.size == 0 or not (b.min() >= -_TWO_PI and b.max() < 2.0 * _TWO_PI):
        return np.pi - np.mod(b, _TWO_PI)
    return np.pi - np.where(b < 0.0, b + _TWO_PI, np.where(b >= _TWO_PI, b - _TWO_PI, b))


def _kernels_for(xy: object) -> ModuleType | None:
    """The compiled transforms where ``xy`` is a float64 (N, >= 2) array with rows (their one layout), else None."""
    if type(xy) is not np.ndarray or xy.dtype != _F64 or xy.ndim != 2 or xy.shape[1] < 2 or xy.shape[0] == 0:
        return None
    return geometry_kernels()


def rot2(yaw: float) -> np.ndarray:
    """2x2 rotation matrix for a CCW angle."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])


def world_to_local_xy(xy: np.ndarray, pose: Pose) -> np.ndarray:
    """(N, 2) world points into the frame of ``pose`` (x forward, y left)."""
    c, s = np.cos(pose.yaw), np.sin(pose.yaw)
    kernels = _kernels_for(xy)
    if kernels is not None and np.ndim(c) == 0:
        return kernels.to_local(xy, float(pose.x), float(pose.y), float(c), float(s))
    dx = xy[:, 0] - pose.x
    dy = xy[:, 1] - pose.y
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=1)


def local_to_world_xy(xy: np.ndarray, pose: Pose) -> np.ndarray:
    """(N, 2) points in the frame of ``pose`` into the world frame."""
    c, s = np.cos(pose.yaw), np.sin(pose.yaw)
    kernels = _kernels_for(xy)
    if kernels is not None and np.ndim(c) == 0:
        return kernels.to_world(xy, float(pose.x), float(pose.y), float(c), float(s))
    return np.stack([pose.x + c * xy[:, 0] - s * xy[:, 1], pose.y + s * xy[:, 0] + c * xy[:, 1]], axis=1)


def rotate_xy(v: np.ndarray, yaw: float) -> np.ndarray:
    """Rotate (N, 2) vectors by a CCW angle."""
    c, s = np.cos(yaw), np.sin(yaw)
    kernels = _kernels_for(v)
    if kernels is not None and np.ndim(c) == 0:
        return kernels.rotate(v, float(c), float(s))
    return np.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]], axis=1)


def relative_transform(sender: Pose, ego: Pose) -> tuple[np.ndarray, np.ndarray, float]:
    """Rotation R (2x2), translation t (2,) and yaw offset taking sender-frame points to the ego frame.

    ``p_ego = R @ p_sender + t`` (the paper's Eq. 1 restricted to the ground plane).
    """
    dyaw = sender.yaw - ego.yaw
    r = rot2(dyaw)
    # rot2(-ego.yaw) @ (dx, dy) written out (no BLAS: the same rounding on every CPU).
    (a, b), (c, d) = rot2(-ego.yaw).tolist()
    dx, dy = sender.x - ego.x, sender.y - ego.y
    t = np.array([a * dx + b * dy, c * dx + d * dy])
    return r, t, float(dyaw)


def box_corners(pos_xy: np.ndarray, yaw: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    """(N, 4, 2) BEV box corners (front-left, rear-left, rear-right, front-right)."""
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = 0.5 * length, 0.5 * width
    lx = np.stack([hl, -hl, -hl, hl], axis=1)
    ly = np.stack([hw, hw, -hw, -hw], axis=1)
    x = pos_xy[:, 0:1] + c[:, None] * lx - s[:, None] * ly
    y = pos_xy[:, 1:2] + s[:, None] * lx + c[:, None] * ly
    return np.stack([x, y], axis=2)


def objects_to_world(objects: ObjectSet, pose: Pose) -> ObjectSet:
    """Objects in the frame of ``pose`` into the world frame: position (height added), velocity, wrapped yaw."""
    if len(objects) == 0:
        return objects
    pos, vel, yaw = objects.pos, objects.vel, objects.yaw
    kernels = _kernels_for(pos)
    if kernels is not None and vel.dtype == _F64 and yaw.dtype == _F64:
        # The three transforms below in one compiled pass (the same operations; cos and sin from numpy).
        c, s = np.cos(pose.yaw), np.sin(pose.yaw)
        n = pos.shape[0]
        out_pos, out_vel, out_yaw = np.empty((n, 3)), np.empty((n, 2)), np.empty(n)
        if np.ndim(c) == 0 and kernels.objects_to_world(
            pos, vel, yaw, float(pose.x), float(pose.y), float(pose.z), float(c), float(s), float(pose.yaw),
            out_pos, out_vel, out_yaw,
        ):  # fmt: skip
            return objects.updated(pos=out_pos, vel=out_vel, yaw=out_yaw)
    xy = local_to_world_xy(objects.pos[:, :2], pose)
    return objects.updated(
        pos=np.column_stack([xy, objects.pos[:, 2] + pose.z]),
        vel=rotate_xy(objects.vel, pose.yaw),
        yaw=wrap_angle(objects.yaw + pose.yaw),
    )


def objects_to_local(objects: ObjectSet, pose: Pose) -> ObjectSet:
    """World-frame objects into the frame of ``pose``: position (height removed), velocity, wrapped yaw."""
    if len(objects) == 0:
        return objects
    xy = world_to_local_xy(objects.pos[:, :2], pose)
    return objects.updated(
        pos=np.column_stack([xy, objects.pos[:, 2] - pose.z]),
        vel=rotate_xy(objects.vel, -pose.yaw),
        yaw=wrap_angle(objects.yaw - pose.yaw),
    )
