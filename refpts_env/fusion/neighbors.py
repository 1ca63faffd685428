"""Radius pair search between two planar point sets (the gate of Eq. 2: ``|a_i - b_j| < radius``).

Tuned for the per-call overhead that dominates at fusion sizes (hundreds to a few thousand points):
small inputs compare all distances; otherwise the larger set is indexed, by a sorted sweep along the
longer axis when the windows are nearly empty, else by a uniform grid, instead of building KD-trees
(which remain the fallback for inputs those handle badly). Every path keeps a pair by the KD-tree's
arithmetic, so all give the pairs of the KD-tree query. ``tests/test_association.py`` checks each
path against ``scipy.spatial.cKDTree``; ``benchmarks/association.py`` times each against the tree.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from refpts_env.kernels import neighbor_kernels

_F64 = np.dtype(np.float64)
_EMPTY = np.zeros(0, dtype=np.int64)
#: Pairs found by an index: query rows, indexed rows, distances, coordinate differences (or None).
_Found = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]
_BRUTE_MAX = 8192  # queries up to this many point pairs: all distances, no index


def radius_pairs(a_xy: np.ndarray, b_xy: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All pairs ``(i, j)`` with ``|a_i - b_j| < radius`` and their distances.

    Small inputs compare all distances. Otherwise the larger set is indexed and queried with the
    smaller one: a sweep along the longer axis when the windows are nearly empty, else a uniform grid
    (cells at least ``2 radius`` wide); KD-trees serve inputs these would handle badly (non-finite
    values, extreme coordinates, dense clumps) and a radius that is not positive and finite.
    Distances are ``sqrt(dx * dx + dy * dy)`` and a pair is kept when its squared distance is at most
    ``radius**2`` and its distance below ``radius``, exactly as the KD-tree path computes them, so
    both give identical results.

    Returns:
        ``(i, j, d)`` with ``i`` indexing ``a_xy`` and ``j`` indexing ``b_xy`` (sorted by i, then j).
    """
    if len(a_xy) == 0 or len(b_xy) == 0:
        return _EMPTY, _EMPTY, np.zeros(0)
    a_xy = np.asarray(a_xy, dtype=np.float64)
    b_xy = np.asarray(b_xy, dtype=np.float64)
    if a_xy.ndim != 2 or b_xy.ndim != 2 or a_xy.shape[1] != 2 or b_xy.shape[1] != 2:
        return _kdtree_pairs(a_xy, b_xy, radius)
    return radius_pairs_xy(a_xy[:, 0], a_xy[:, 1], b_xy[:, 0], b_xy[:, 1], radius)


def radius_pairs_xy(
    ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray, radius: float, *, sort: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`radius_pairs` on coordinates given as 1-D float64 columns (views are fine).

    Hot paths keep x and y apart: gathering rows of an (N, 2) array is several times slower in
    numpy than gathering two 1-D columns.

    Args:
        sort: order the pairs by ``i``, then ``j``; False leaves them in any order (cheaper; pass
            ``ties="index"`` to :func:`assign` to keep its results independent of the order).
    """
    i, j, d, _, _ = _pairs(ax, ay, bx, by, radius, sort=sort, diffs=False)
    return i, j, d


def radius_pairs_diff(
    ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray, radius: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`radius_pairs_xy` in any order, plus each pair's coordinate differences ``(u, v)``.

    ``(u, v)`` is ``(x_a - x_b, y_a - y_b)`` up to sign and order, so ``np.hypot(u, v)`` is exactly
    ``np.hypot`` of the difference, without gathering the coordinates again.
    """
    i, j, d, u, v = _pairs(ax, ay, bx, by, radius, sort=False, diffs=True)
    return i, j, d, u, v  # type: ignore[return-value]


def _pairs(
    ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray, radius: float, *, sort: bool, diffs: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    na, nb = ax.size, bx.size
    if na == 0 or nb == 0:
        return _EMPTY, _EMPTY, np.zeros(0), np.zeros(0), np.zeros(0)
    radius = float(radius)
    found = None
    if 0.0 < radius < np.inf:
        if na * nb <= _BRUTE_MAX:
            return _brute_pairs(ax, ay, bx, by, radius, diffs)
        # Index the larger set, query with the smaller one.
        swap = na > nb
        found = _indexed_pairs(bx, by, ax, ay, radius, diffs) if swap else _indexed_pairs(ax, ay, bx, by, radius, diffs)
    if found is None:
        i, j, d = _kdtree_xy(ax, ay, bx, by, radius)
        if not diffs:
            return i, j, d, None, None
        return i, j, d, ax[i] - bx[j], ay[i] - by[j]
    iq, ig, d, u, v = found
    i, j = (ig, iq) if swap else (iq, ig)
    if sort:  # (only without diffs: radius_pairs_diff leaves the order)
        o = (i * nb + j).argsort()  # unique keys
        i, j, d = i[o], j[o], d[o]
    return i, j, d, u, v


def _brute_pairs(ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray, radius: float, diffs: bool) -> _Found:
    """All ``na x nb`` distances (small inputs, where indexing costs more); pairs sorted by i, then j."""
    kernels = neighbor_kernels()
    if kernels is not None and ax.dtype == _F64 and ay.dtype == _F64 and bx.dtype == _F64 and by.dtype == _F64:
        ij, dd = kernels.brute_pairs(ax, ay, bx, by, radius, radius * radius)
        return (ij[0], ij[1], dd[0], dd[1], dd[2]) if diffs else (ij[0], ij[1], dd[0], None, None)
    nb = bx.size
    du = ax[:, None] - bx
    dv = ay[:, None] - by
    d2 = (du * du + dv * dv).ravel()
    k = (d2 <= radius * radius).nonzero()[0]  # row-major: sorted by i, then j
    d = np.sqrt(d2[k])
    keep = d < radius
    k = k[keep]
    if not diffs:
        return k // nb, k % nb, d[keep], None, None
    return k // nb, k % nb, d[keep], du.ravel()[k], dv.ravel()[k]


def _indexed_pairs(
    qx: np.ndarray, qy: np.ndarray, gx: np.ndarray, gy: np.ndarray, radius: float, diffs: bool
) -> _Found | None:
    """Pairs (query index, indexed point, distance) within ``radius``, unsorted; None: use the KD-tree.

    Candidates come from a sweep along the longer axis (sorted coordinates, one window per query)
    when the windows are nearly empty, else from a uniform grid; both are then filtered exactly.
    """
    x0, x1, y0, y1 = gx.min(), gx.max(), gy.min(), gy.max()
    if not np.isfinite(x1 - x0 + y1 - y0 + qx.sum() + qy.sum()):
        return None
    w = radius * (1.0 + 1e-6)  # margin: rounding must never drop a neighbour from a window or cell
    if max(-x0, x1, -y0, y1) > w * 1e8:  # (the largest magnitude: x0 <= x1, y0 <= y1)
        return None  # coordinates too large for that margin
    sx, sy = float(x1 - x0), float(y1 - y0)
    along = max(sx, sy)
    if qx.size * gx.size * min(1.0, 2.0 * w / max(along, 1e-300)) <= 2.0 * (qx.size + gx.size) + 256:
        if sx >= sy:
            found = _sweep_pairs(qx, qy, gx, gy, radius, w, diffs)
        else:
            found = _sweep_pairs(qy, qx, gy, gx, radius, w, diffs)
        if found is not None:
            return found
    return _grid_pairs(qx, qy, gx, gy, radius, w, float(x0), float(y0), sx, sy, diffs)


def _sweep_pairs(
    qa: np.ndarray, qb: np.ndarray, ga: np.ndarray, gb: np.ndarray, radius: float, w: float, diffs: bool
) -> _Found | None:
    """Candidates from windows ``|qa - ga| <= w`` along one axis (``b`` is the other); None: too many."""
    order = ga.argsort()
    sa = ga[order]
    s0 = sa.searchsorted(qa - w, "left")
    cnt = sa.searchsorted(qa + w, "right") - s0
    ends = cnt.cumsum()
    total = int(ends[-1])
    if total > 16 * (qa.size + ga.size) + 1024:
        return None
    iq = np.arange(qa.size).repeat(cnt)
    ig = order[np.arange(total) + (s0 - (ends - cnt)).repeat(cnt)]
    return _exact(qa, qb, ga, gb, iq, ig, radius, diffs)


def _exact(
    qa: np.ndarray,
    qb: np.ndarray,
    ga: np.ndarray,
    gb: np.ndarray,
    iq: np.ndarray,
    ig: np.ndarray,
    radius: float,
    diffs: bool,
) -> _Found:
    """The candidate pairs within ``radius``, with the KD-tree's arithmetic and bounds."""
    da = qa[iq] - ga[ig]
    db = qb[iq] - gb[ig]
    d2 = da * da + db * db
    k = (d2 <= radius * radius).nonzero()[0]
    d = np.sqrt(d2[k])
    keep = d < radius
    k = k[keep]
    if not diffs:
        return iq[k], ig[k], d[keep], None, None
    return iq[k], ig[k], d[keep], da[k], db[k]


def _grid_pairs(
    qx: np.ndarray,
    qy: np.ndarray,
    gx: np.ndarray,
    gy: np.ndarray,
    radius: float,
    w: float,
    x0: float,
    y0: float,
    sx: float,
    sy: float,
    diffs: bool,
) -> _Found | None:
    """Candidates from a uniform grid over ``g`` (bounding box ``x0, y0, sx, sy``); None: use the KD-tree.

    Cells are at least ``2 w`` wide, so the disc of radius ``w`` around a query lies in the 2 x 2
    cells around the cell corner nearest to it.
    """
    cell = 2.0 * w
    cap = 2 * gx.size + 64  # table entries: about as many as points (empty cells cost too)
    if (sx / cell + 3.0) * (sy / cell + 3.0) > cap:
        cell = max(cell, float(np.sqrt(sx * sy / cap)), (sx + sy) / (0.5 * cap))
    nx = int(sx / cell) + 1
    ny = int(sy / cell) + 1
    # Cell table padded by one empty cell on every side, so every 2x2 block is inside it;
    # ``start[k]`` = grid points in cells before k (x-major), ``order`` lists them cell by cell.
    stride = ny + 2
    ix = np.minimum((gx - x0) / cell, nx - 1).astype(np.int64)
    iy = np.minimum((gy - y0) / cell, ny - 1).astype(np.int64)
    key = (ix + 1) * stride + (iy + 1)
    order = key.argsort()
    start = np.zeros((nx + 2) * stride + 1, np.int64)
    np.cumsum(np.bincount(key, minlength=(nx + 2) * stride), out=start[1:])
    # The block's lower-left cell, padded: floor(f - 1/2) + 1. Queries outside the grid are clamped
    # to its border: extra candidates, never missed ones.
    bx = ((qx - x0) / cell + 0.5).clip(0.0, nx).astype(np.int64)
    by = ((qy - y0) / cell + 0.5).clip(0.0, ny).astype(np.int64)
    k0 = (bx * stride + by)[:, None] + np.array([0, stride])  # two x-strips of two cells each
    s0 = start[k0].ravel()
    cnt = start[k0 + 2].ravel() - s0
    ends = cnt.cumsum()
    total = int(ends[-1])
    if total > 32 * (qx.size + gx.size) + 4096:
        return None  # clumped points in coarse cells: the tree is faster
    iq = (np.arange(2 * qx.size) // 2).repeat(cnt)
    ig = order[np.arange(total) + (s0 - (ends - cnt)).repeat(cnt)]
    return _exact(qx, qy, gx, gy, iq, ig, radius, diffs)


def _kdtree_xy(
    ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray, radius: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_kdtree_pairs` on columns; points with a non-finite coordinate never pair (trees reject them)."""
    fa = np.isfinite(ax) & np.isfinite(ay)
    fb = np.isfinite(bx) & np.isfinite(by)
    if fa.all() and fb.all():
        return _kdtree_pairs(np.column_stack([ax, ay]), np.column_stack([bx, by]), radius)
    ia, ib = fa.nonzero()[0], fb.nonzero()[0]
    if ia.size == 0 or ib.size == 0:
        return _EMPTY, _EMPTY, np.zeros(0)
    i, j, d = _kdtree_pairs(np.column_stack([ax[ia], ay[ia]]), np.column_stack([bx[ib], by[ib]]), radius)
    return ia[i], ib[j], d  # still sorted by i, then j: ia and ib increase


def _kdtree_pairs(a_xy: np.ndarray, b_xy: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ta = cKDTree(a_xy)
    tb = cKDTree(b_xy)
    sdm = ta.sparse_distance_matrix(tb, radius, output_type="ndarray")
    i = sdm["i"].astype(np.int64)
    j = sdm["j"].astype(np.int64)
    d = sdm["v"].astype(np.float64)
    strict = d < radius  # Eq. 2 is a strict inequality; the tree's bound is inclusive
    i, j, d = i[strict], j[strict], d[strict]
    o = np.lexsort((j, i))
    return i[o], j[o], d[o]
