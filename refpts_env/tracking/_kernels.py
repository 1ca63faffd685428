"""Compiled (numba) Kalman predict and update of :mod:`refpts_env.tracking.kalman`, track by track.

Imported lazily through :func:`refpts_env.kernels.kalman_kernels`; without numba the numpy functions run.
Each entry is computed with the numpy path's operations in its order: every matrix product an index-order
sum of products (``((a0 b0 + a1 b1) + a2 b2) + ...``, each product and sum rounded once), the solve the
same Gauss-Jordan elimination (the pivot row divided by its pivot, then every row, the pivot row included,
less its factor times the pivot row as it was). numba's defaults (no fastmath) fuse no multiply-add, so
both give the same bits (``tests/test_tracker.py`` compares them).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def _mm(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:  # pragma: no cover - compiled
    """``out = a @ b`` (2-D), the sum over the inner index in index order (:func:`kalman.matmul`)."""
    n, m = a.shape
    k = b.shape[1]
    for i in range(n):
        for j in range(k):
            s = a[i, 0] * b[0, j]
            if m > 1:
                s = s + a[i, 1] * b[1, j]
                for q in range(2, m):
                    s = s + a[i, q] * b[q, j]
            out[i, j] = s


@njit(cache=True)
def predict(
    x: np.ndarray, p: np.ndarray, f: np.ndarray, q: np.ndarray, x_out: np.ndarray, p_out: np.ndarray
) -> None:  # pragma: no cover - compiled
    """``F x`` and ``F P F^T + Q`` of every track into ``x_out`` (N, 4), ``p_out`` (N, 4, 4)."""
    ft = f.T.copy()
    fp = np.empty((4, 4))
    fpf = np.empty((4, 4))
    row = np.empty((1, 4))
    xr = np.empty((1, 4))
    for n in range(x.shape[0]):
        for j in range(4):
            xr[0, j] = x[n, j]
        _mm(xr, ft, row)
        for j in range(4):
            x_out[n, j] = row[0, j]
        _mm(f, p[n], fp)
        _mm(fp, ft, fpf)
        for i in range(4):
            for j in range(4):
                p_out[n, i, j] = fpf[i, j] + q[i, j]


@njit(cache=True)
def update(
    x: np.ndarray, p: np.ndarray, z: np.ndarray, r: np.ndarray, x_out: np.ndarray, p_out: np.ndarray
) -> None:  # pragma: no cover - compiled
    """The update with measurements of the first ``k`` state components (:func:`kalman.update`), Joseph form."""
    k = z.shape[1]
    aug = np.empty((k, k + 4))
    piv = np.empty(k + 4)
    gain = np.empty((4, k))
    innov = np.empty((k, 1))
    upd = np.empty((4, 1))
    ikh = np.empty((4, 4))
    ikh_t = np.empty((4, 4))
    gain_t = np.empty((k, 4))
    a1 = np.empty((4, 4))
    a2 = np.empty((4, 4))
    c1 = np.empty((4, k))
    c2 = np.empty((4, 4))
    for n in range(x.shape[0]):
        pn = p[n]
        # [S | P H^T transposed], S = P[:k, :k] + R.
        for i in range(k):
            for j in range(k):
                aug[i, j] = pn[i, j] + r[i, j]
            for c in range(4):
                aug[i, k + c] = pn[c, i]
        for j in range(k):
            pv = aug[j, j]
            for c in range(k + 4):
                aug[j, c] = aug[j, c] / pv
            for c in range(k + 4):
                piv[c] = aug[j, c]
            for i in range(k):
                fi = 0.0 if i == j else aug[i, j]
                for c in range(k + 4):
                    aug[i, c] = aug[i, c] - fi * piv[c]
        for i in range(4):
            for c in range(k):
                gain[i, c] = aug[c, k + i]
        for c in range(k):
            innov[c, 0] = z[n, c] - x[n, c]
        _mm(gain, innov, upd)
        for i in range(4):
            x_out[n, i] = x[n, i] + upd[i, 0]
        for i in range(4):
            for c in range(4):
                eye = 1.0 if i == c else 0.0
                ikh[i, c] = eye - gain[i, c] if c < k else eye
        for i in range(4):
            for c in range(4):
                ikh_t[c, i] = ikh[i, c]
            for c in range(k):
                gain_t[c, i] = gain[i, c]
        _mm(ikh, pn, a1)
        _mm(a1, ikh_t, a2)
        _mm(gain, r, c1)
        _mm(c1, gain_t, c2)
        for i in range(4):
            for c in range(4):
                p_out[n, i, c] = a2[i, c] + c2[i, c]
