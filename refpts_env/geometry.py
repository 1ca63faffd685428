"""Planar rigid transforms between the world frame and agent frames (vectorized)."""

from __future__ import annotations

import numpy as np

from refpts_env.types import Pose


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Wrap angles to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=np.float64), 2.0 * np.pi)


def rot2(yaw: float) -> np.ndarray:
    """2x2 rotation matrix for a CCW angle."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])


def world_to_local_xy(xy: np.ndarray, pose: Pose) -> np.ndarray:
    """(N, 2) world points into the frame of ``pose`` (x forward, y left)."""
    c, s = np.cos(pose.yaw), np.sin(pose.yaw)
    dx = xy[:, 0] - pose.x
    dy = xy[:, 1] - pose.y
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=1)


def local_to_world_xy(xy: np.ndarray, pose: Pose) -> np.ndarray:
    """(N, 2) points in the frame of ``pose`` into the world frame."""
    c, s = np.cos(pose.yaw), np.sin(pose.yaw)
    return np.stack([pose.x + c * xy[:, 0] - s * xy[:, 1], pose.y + s * xy[:, 0] + c * xy[:, 1]], axis=1)


def rotate_xy(v: np.ndarray, yaw: float) -> np.ndarray:
    """Rotate (N, 2) vectors by a CCW angle."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]], axis=1)


def relative_transform(sender: Pose, ego: Pose) -> tuple[np.ndarray, np.ndarray, float]:
    """Rotation R (2x2), translation t (2,) and yaw offset taking sender-frame points to the ego frame.

    ``p_ego = R @ p_sender + t`` (the paper's Eq. 1 restricted to the ground plane).
    """
    dyaw = sender.yaw - ego.yaw
    r = rot2(dyaw)
    t = rot2(-ego.yaw) @ np.array([sender.x - ego.x, sender.y - ego.y])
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
