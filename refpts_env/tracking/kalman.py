"""Batched constant-velocity Kalman filter, state ``[x, y, vx, vy]`` (one row per track)."""

from __future__ import annotations

import numpy as np

_EYE4 = np.eye(4)
_EYE4.flags.writeable = False


def cv_model(dt: float, accel_std: float) -> tuple[np.ndarray, np.ndarray]:
    """Transition ``F`` (4, 4) and white-noise-acceleration process noise ``Q`` (4, 4) for step ``dt``."""
    f = np.eye(4)
    f[0, 2] = f[1, 3] = dt
    q2 = np.array([[dt**4 / 4.0, dt**3 / 2.0], [dt**3 / 2.0, dt**2]]) * accel_std**2
    q = np.zeros((4, 4))
    q[np.ix_([0, 2], [0, 2])] = q2
    q[np.ix_([1, 3], [1, 3])] = q2
    return f, q


def predict(x: np.ndarray, p: np.ndarray, f: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Predict (N, 4) states and (N, 4, 4) covariances one step."""
    return x @ f.T, f @ p @ f.T + q


def update(x: np.ndarray, p: np.ndarray, z: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Update with measurements of the first ``k`` state components (``H = [I_k 0]``).

    Args:
        x: (N, 4) states; p: (N, 4, 4) covariances.
        z: (N, k) measurements, k = 2 (position) or 4 (position and velocity).
        r: (k, k) measurement noise.

    Returns:
        Updated ``(x, p)``; Joseph form keeps the covariance symmetric positive definite.
    """
    k = z.shape[1]
    s = p[:, :k, :k] + r
    pht = p[:, :, :k]  # P H^T
    gain = np.linalg.solve(s, pht.swapaxes(1, 2)).swapaxes(1, 2)  # (N, 4, k) = P H^T S^-1 (S symmetric)
    innov = z - x[:, :k]
    x_new = x + np.einsum("nik,nk->ni", gain, innov)
    # I - K H, column blocks written directly (broadcast_to + copy costs twice as much at tracker sizes).
    ikh = np.empty(p.shape)
    np.subtract(_EYE4[:, :k], gain, out=ikh[:, :, :k])
    ikh[:, :, k:] = _EYE4[:, k:]
    p_new = ikh @ p @ ikh.swapaxes(1, 2) + gain @ r @ gain.swapaxes(1, 2)
    return x_new, p_new
