"""Rotated BEV IoU and score-ordered non-maximum suppression (the late-fusion baseline's core)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from refpts_env.geometry import box_corners

_MAXV = 8  # the intersection of two convex quadrilaterals has at most 8 vertices


def _cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return (a[..., 0] - o[..., 0]) * (b[..., 1] - o[..., 1]) - (a[..., 1] - o[..., 1]) * (b[..., 0] - o[..., 0])


def _area(poly: np.ndarray) -> np.ndarray:
    """Shoelace area of padded polygons (M, V, 2); padding repeats the last vertex (adds zero)."""
    x, y = poly[..., 0], poly[..., 1]
    return 0.5 * np.abs(np.sum(x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y, axis=1))


def rotated_iou(a_corners: np.ndarray, b_corners: np.ndarray) -> np.ndarray:
    """Pairwise IoU of rotated rectangles, row by row.

    Sutherland-Hodgman clipping of ``a`` by each edge of ``b``, vectorized over the M pairs.

    Args:
        a_corners, b_corners: (M, 4, 2) corners, counter-clockwise (as :func:`geometry.box_corners`).

    Returns:
        (M,) IoU in [0, 1].
    """
    m = a_corners.shape[0]
    if m == 0:
        return np.zeros(0)
    poly = np.repeat(a_corners[:, -1:, :], _MAXV, axis=1)
    poly[:, :4] = a_corners
    count = np.full(m, 4)
    idx = np.arange(_MAXV)
    for k in range(4):
        c0 = b_corners[:, k][:, None, :]
        c1 = b_corners[:, (k + 1) % 4][:, None, :]
        nxt_idx = np.where(idx[None, :] + 1 < count[:, None], idx[None, :] + 1, 0)
        p = poly
        q = np.take_along_axis(poly, nxt_idx[..., None], axis=1)
        valid = idx[None, :] < count[:, None]
        sp = _cross(c0, c1, p)
        sq = _cross(c0, c1, q)
        in_p = sp >= 0
        in_q = sq >= 0
        denom = sp - sq
        tt = np.divide(sp, denom, out=np.zeros_like(sp), where=denom != 0)
        inter = p + tt[..., None] * (q - p)
        emit_p = valid & in_p
        emit_i = valid & (in_p != in_q)
        cand = np.stack([p, inter], axis=2).reshape(m, 2 * _MAXV, 2)
        emit = np.stack([emit_p, emit_i], axis=2).reshape(m, 2 * _MAXV)
        # Compaction without sorting: scatter emitted vertices to their running position, then pad
        # with the last emitted one (at most 8 survive clipping a convex quad by a convex quad).
        count = np.minimum(emit.sum(axis=1), _MAXV)
        slot = np.cumsum(emit, axis=1) - 1
        rr, cc = np.nonzero(emit & (slot < _MAXV))
        poly = np.zeros((m, _MAXV, 2))
        poly[rr, slot[rr, cc]] = cand[rr, cc]
        last = poly[np.arange(m), np.maximum(count - 1, 0)]
        poly = np.where((idx[None, :] < count[:, None])[..., None], poly, last[:, None, :])
    inter_area = np.where(count >= 3, _area(poly), 0.0)
    area_a = _area(a_corners)
    area_b = _area(b_corners)
    union = area_a + area_b - inter_area
    return np.divide(inter_area, union, out=np.zeros(m), where=union > 0)


def nms_bev(
    xy: np.ndarray,
    yaw: np.ndarray,
    size: np.ndarray,
    score: np.ndarray,
    *,
    criterion: str = "iou",
    iou_threshold: float = 0.15,
    center_threshold_m: float = 2.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Score-ordered greedy NMS in bird's-eye view.

    A box is suppressed by a higher-scoring *kept* box overlapping it (IoU > threshold, or centre
    distance < threshold). Computed in vectorized rounds on the sparse overlap graph; the result
    equals the classic sequential loop (ties in score broken by lower index first).

    Args:
        xy: (N, 2) centres; yaw: (N,); size: (N, 3) length/width/height; score: (N,).
        criterion: ``iou`` or ``center``.

    Returns:
        ``(keep, suppressor)``: indices of kept boxes in descending score order, and (N,) the index of
        the kept box that suppressed each box (itself for kept boxes).
    """
    n = len(xy)
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    rank = np.empty(n, np.int64)
    rank[np.lexsort((np.arange(n), -score))] = np.arange(n)  # 0 = best
    pairs = _overlapping(xy, yaw, size, criterion, iou_threshold, center_threshold_m)
    # Orient each edge from the better box (hi) to the worse one (lo).
    swap = rank[pairs[:, 0]] > rank[pairs[:, 1]]
    hi = np.where(swap, pairs[:, 1], pairs[:, 0])
    lo = np.where(swap, pairs[:, 0], pairs[:, 1])
    state = np.zeros(n, np.int8)  # 0 undecided, 1 kept, 2 suppressed
    suppressor = np.arange(n)
    while True:
        und = state == 0
        if not und.any():
            break
        # Kept: undecided boxes with no undecided or kept better neighbour.
        blocking = state[hi] != 2
        blocked = np.zeros(n, bool)
        blocked[lo[blocking]] = True
        state[und & ~blocked] = 1
        # Suppressed: undecided boxes with a kept better neighbour (the best such one is recorded).
        hit = (state[hi] == 1) & (state[lo] == 0)
        if hit.any():
            h, lo_h = hi[hit], lo[hit]
            o = np.lexsort((rank[h], lo_h))
            lo_s, h_s = lo_h[o], h[o]
            first = np.r_[True, lo_s[1:] != lo_s[:-1]]
            suppressor[lo_s[first]] = h_s[first]
            state[lo_s] = 2
    keep = np.flatnonzero(state == 1)
    return keep[np.argsort(rank[keep])], suppressor


def _overlapping(
    xy: np.ndarray, yaw: np.ndarray, size: np.ndarray, criterion: str, iou_threshold: float, center_threshold_m: float
) -> np.ndarray:
    """(P, 2) pairs of boxes that suppress one another: IoU above the threshold, or centres closer than it."""
    tree = cKDTree(xy)
    if criterion == "center":
        pairs = tree.query_pairs(center_threshold_m, output_type="ndarray")
        if len(pairs):
            d = np.linalg.norm(xy[pairs[:, 0]] - xy[pairs[:, 1]], axis=1)
            pairs = pairs[d < center_threshold_m]
    elif criterion == "iou":
        half_diag = 0.5 * np.hypot(size[:, 0], size[:, 1])
        pairs = tree.query_pairs(2.0 * float(half_diag.max()), output_type="ndarray")
        if len(pairs):
            # Circumscribed circles must intersect for the boxes to.
            d = np.linalg.norm(xy[pairs[:, 0]] - xy[pairs[:, 1]], axis=1)
            pairs = pairs[d < half_diag[pairs[:, 0]] + half_diag[pairs[:, 1]]]
        if len(pairs):
            corners = box_corners(xy, yaw, size[:, 0], size[:, 1])
            # Upper bound from the axis-aligned hulls: skip the exact clip where it cannot pass.
            lo, hi = corners.min(axis=1), corners.max(axis=1)
            a, b = pairs[:, 0], pairs[:, 1]
            ext = np.clip(np.minimum(hi[a], hi[b]) - np.maximum(lo[a], lo[b]), 0.0, None)
            area = size[:, 0] * size[:, 1]
            ub = np.minimum(ext[:, 0] * ext[:, 1], np.minimum(area[a], area[b]))
            pairs = pairs[ub > iou_threshold * (area[a] + area[b] - ub)]
            iou = rotated_iou(corners[pairs[:, 0]], corners[pairs[:, 1]])
            pairs = pairs[iou > iou_threshold]
    else:
        raise ValueError(f"criterion must be 'iou' or 'center', got {criterion!r}")
    return pairs.reshape(-1, 2).astype(np.int64)
