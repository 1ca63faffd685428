"""Batched constant-velocity Kalman filter, state ``[x, y, vx, vy]`` (one row per track).

Every product is elementwise numpy arithmetic in a fixed order, never BLAS or LAPACK: a matrix
product or solve through OpenBLAS rounds differently with the kernel it picks for the CPU (fused
multiply-adds or not, blocking), so the same seed gave tracks that differed in the last bits between
machines (``tests/test_env_determinism.py`` steps the kernels down and compares). numpy's
``multiply``, ``add``, ``subtract`` and ``divide`` round each element once, on every CPU and SIMD
width, so these give the same bits everywhere.
"""

from __future__ import annotations

import numpy as np

from refpts_env.kernels import f64, kalman_kernels

_EYE4 = np.eye(4)
_EYE4.flags.writeable = False


def cv_model(dt: float, accel_std: float) -> tuple[np.ndarray, np.ndarray]:
    """Transition ``F`` (4, 4) and white-noise-acceleration process noise ``Q`` (4, 4) for step ``dt``."""
    f = np.eye(4)
    f[0, 2] = f[1, 3] = dt
    # The entries of [[dt^4/4, dt^3/2], [dt^3/2, dt^2]] * accel_std^2, each one product (the same as the
    # elementwise product of that array), written into the (x, vx) and (y, vy) blocks by scalar stores
    # (``np.ix_`` assignments cost several microseconds, once per new step length).
    a2 = accel_std**2
    q_pp, q_pv, q_vv = dt**4 / 4.0 * a2, dt**3 / 2.0 * a2, dt**2 * a2
    q = np.zeros((4, 4))
    for p_, v_ in ((0, 2), (1, 3)):
        q[p_, p_], q[p_, v_], q[v_, p_], q[v_, v_] = q_pp, q_pv, q_pv, q_vv
    return f, q


def matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a @ b`` over the last two axes (leading axes broadcast), without BLAS.

    Each entry is the sum of products in index order, ``((a0 b0 + a1 b1) + a2 b2) + ...``, each
    product and sum rounded once: the same bits on every CPU. (It is ``a @ b`` up to that rounding.)
    """
    prod = a[..., :, :, None] * b[..., None, :, :]  # (..., n, m, k): every product, one call
    m = prod.shape[-2]
    if m == 1:
        return prod[..., 0, :].copy()
    out = prod[..., 0, :] + prod[..., 1, :]
    for j in range(2, m):
        out += prod[..., j, :]
    return out


def solve_spd(s: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``solve(s, b)`` for (N, k, k) symmetric positive definite ``s`` and (N, k, m) ``b``, without LAPACK.

    Gauss-Jordan elimination without pivoting (every pivot of a positive definite matrix is
    positive), rows in index order, in fixed-order elementwise arithmetic. Eliminating column ``j``
    from its own pivot row subtracts ``0 * row``, which leaves every finite value as it was.
    """
    k = s.shape[-1]
    aug = np.concatenate([s, b], axis=-1)
    for j in range(k):
        aug[:, j, :] /= aug[:, j, j : j + 1].copy()
        f = aug[:, :, j].copy()
        f[:, j] = 0.0
        aug -= f[:, :, None] * aug[:, None, j, :]
    return aug[:, :, k:]


def mahalanobis2(diff: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(P,) squared Mahalanobis distances ``d^T S^-1 d`` of (P, 2) differences under (P, 2, 2) covariances.

    With ``y = S^-1 d`` from :func:`solve_spd` and the products in index order (no LAPACK).
    """
    y = solve_spd(s, diff[:, :, None])[:, :, 0]
    return diff[:, 0] * y[:, 0] + diff[:, 1] * y[:, 1]


def predict(x: np.ndarray, p: np.ndarray, f: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Predict (N, 4) states and (N, 4, 4) covariances one step: ``F x`` and ``F P F^T + Q``.

    Compiled when numba is installed (:mod:`~refpts_env.tracking._kernels`: the same bits), else
    :func:`predict_numpy`.
    """
    kernels = kalman_kernels()
    if kernels is None:
        return predict_numpy(x, p, f, q)
    x_out, p_out = np.empty(x.shape), np.empty(p.shape)
    kernels.predict(f64(x), f64(p), f64(f), f64(q), x_out, p_out)
    return x_out, p_out


def predict_numpy(x: np.ndarray, p: np.ndarray, f: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`predict` in numpy (no numba; the kernel's reference)."""
    return matmul(x[:, None, :], f.T)[:, 0, :], matmul(matmul(f, p), f.T) + q


def update(x: np.ndarray, p: np.ndarray, z: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Update with measurements of the first ``k`` state components (``H = [I_k 0]``).

    Compiled when numba is installed (:mod:`~refpts_env.tracking._kernels`: the same bits), else
    :func:`update_numpy`.

    Args:
        x: (N, 4) states; p: (N, 4, 4) covariances.
        z: (N, k) measurements, k = 2 (position) or 4 (position and velocity).
        r: (k, k) measurement noise.

    Returns:
        Updated ``(x, p)``; Joseph form keeps the covariance symmetric positive definite.
    """
    kernels = kalman_kernels()
    if kernels is None:
        return update_numpy(x, p, z, r)
    x_out, p_out = np.empty(x.shape), np.empty(p.shape)
    kernels.update(f64(x), f64(p), f64(z), f64(r), x_out, p_out)
    return x_out, p_out


def update_numpy(x: np.ndarray, p: np.ndarray, z: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`update` in numpy (no numba; the kernel's reference)."""
    k = z.shape[1]
    s = p[:, :k, :k] + r
    pht = p[:, :, :k]  # P H^T
    gain = solve_spd(s, pht.swapaxes(1, 2)).swapaxes(1, 2)  # (N, 4, k) = P H^T S^-1 (S symmetric)
    innov = z - x[:, :k]
    x_new = x + matmul(gain, innov[:, :, None])[:, :, 0]
    # I - K H, column blocks written directly (broadcast_to + copy costs twice as much at tracker sizes).
    ikh = np.empty(p.shape)
    np.subtract(_EYE4[:, :k], gain, out=ikh[:, :, :k])
    ikh[:, :, k:] = _EYE4[:, k:]
    p_new = matmul(matmul(ikh, p), ikh.swapaxes(1, 2)) + matmul(matmul(gain, r), gain.swapaxes(1, 2))
    return x_new, p_new
