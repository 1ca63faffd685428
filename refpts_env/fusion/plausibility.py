"""Plausibility checks on received reference points (defence against faulty or malicious senders).

(a) range: a point farther from the sender than anything it can sense; (b) motion: physically
impossible speed, or a displacement from the same sender's previous report that contradicts the
velocities it claimed; (c) line of sight: handled in :mod:`refpts_env.fusion.refpts`, because it
needs the association with the ego's own detections.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from refpts_env.fusion.association import assign, radius_pairs
from refpts_env.fusion.config import PlausibilityConfig
from refpts_env.geometry import local_to_world_xy, rotate_xy
from refpts_env.types import ObjectSet, Pose


@dataclass(frozen=True, eq=False)
class SenderReport:
    """What a sender claimed last time, in the world frame as the sender believed it."""

    measured_at: float
    xy: np.ndarray  # (N, 2)
    vel: np.ndarray | None  # (N, 2) or None if velocity was not sent
    origin: tuple[float, float] = (0.0, 0.0)  # the sender's believed position (line-of-sight origin)


def sender_report(objects: ObjectSet, sender_pose: Pose, measured_at: float, has_vel: bool) -> SenderReport:
    """A report to remember for the motion check."""
    xy = local_to_world_xy(objects.pos[:, :2], sender_pose)
    vel = rotate_xy(objects.vel, sender_pose.yaw) if has_vel else None
    return SenderReport(float(measured_at), xy, vel, (float(sender_pose.x), float(sender_pose.y)))


def range_violation(objects: ObjectSet, cfg: PlausibilityConfig) -> np.ndarray:
    """(N,) bool: points farther than the maximum sensing range from the sender (check a)."""
    return np.hypot(objects.pos[:, 0], objects.pos[:, 1]) > cfg.max_sensing_range_m


def motion_violation(
    current: SenderReport, previous: SenderReport | None, cfg: PlausibilityConfig, assignment: str = "hungarian"
) -> np.ndarray:
    """(N,) bool: points of ``current`` whose motion is physically impossible (check b).

    A point fails if its claimed speed exceeds ``v_max``; or if, associated one-to-one with a point of
    the same sender's previous report (cost: distance to that point's constant-velocity prediction,
    gate ``v_max * dt + pos_tol``), its position differs from the trapezoidal prediction
    ``x_prev + 0.5 (v_prev + v_now) dt`` by more than ``pos_tol + 0.5 a_max dt^2`` across the sender's
    line of sight (plus ``range_tol_frac`` / ``cross_tol_frac`` times the point's range from the sender along /
    across it: an ellipse), or its velocity
    changed by more than ``a_max dt`` plus a velocity-noise allowance ``pos_tol / max(dt, 0.1)``.
    The check needs velocities in both reports: without them a jump cannot be told from an object
    that left and a new one that appeared. Known false alarm: an honest object vanishing while a new
    one appears within the gate of its prediction in the same frame.
    """
    n = current.xy.shape[0]
    bad = np.zeros(n, bool)
    if current.vel is not None:
        bad |= np.hypot(current.vel[:, 0], current.vel[:, 1]) > cfg.v_max
    if previous is None or previous.xy.shape[0] == 0 or n == 0:
        return bad
    dt = current.measured_at - previous.measured_at
    if not (0.0 < dt <= cfg.history_max_age_s):
        return bad
    radius = cfg.v_max * dt + cfg.pos_tol_m
    if current.vel is None or previous.vel is None:
        return bad
    i, j, d = radius_pairs(current.xy, previous.xy + previous.vel * dt, radius)
    if i.size == 0:
        return bad
    r, c = assign(i, j, d, n, previous.xy.shape[0], assignment)  # type: ignore[arg-type]
    v_now, v_prev = current.vel[r], previous.vel[c]
    pred = previous.xy[c] + 0.5 * (v_prev + v_now) * dt
    err = current.xy[r] - pred
    tol = cfg.pos_tol_m + 0.5 * cfg.a_max * dt * dt
    los = current.xy[r] - np.asarray(current.origin, np.float64)
    rng = np.hypot(los[:, 0], los[:, 1])
    u = los / np.maximum(rng, 1e-9)[:, None]
    along = err[:, 0] * u[:, 0] + err[:, 1] * u[:, 1]
    across = err[:, 0] * u[:, 1] - err[:, 1] * u[:, 0]
    # Elliptic tolerance: semi-axes tol + range_tol_frac * range (along) and tol + cross_tol_frac * range.
    a_tol = tol + cfg.range_tol_frac * rng
    c_tol = tol + cfg.cross_tol_frac * rng
    outside = (along / a_tol) ** 2 + (across / c_tol) ** 2 > 1.0
    acc = np.linalg.norm(v_now - v_prev, axis=1)
    vel_tol = cfg.a_max * dt + cfg.pos_tol_m / max(dt, 0.1)
    bad[r] |= outside | (acc > vel_tol)
    return bad
