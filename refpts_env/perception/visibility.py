"""BEV visibility: the fraction of an object's angular extent not hidden by nearer things.

Everything here is in the sensor's frame with the sensor at the origin. For each
target box, ``n_rays`` rays are cast at evenly spaced interior angles of its angular
extent; a ray is blocked when it enters another box, or crosses a static occluder
segment, before it enters the target. The visible fraction is the share of unblocked
rays. Only (target, box) pairs whose angular extents overlap are ray-tested; callers
should still cull by distance first.

With numba the corners, extents, candidate pairs and ray tests run compiled
(:mod:`refpts_env.perception._kernels`), with the same results as the numpy code (the
path without numba and the kernels' reference).
"""

from __future__ import annotations

from types import ModuleType

import numpy as np

from refpts_env.geometry import world_to_local_xy
from refpts_env.kernels import perception_kernels
from refpts_env.types import Pose

_TINY = 1e-12
_TWO_PI = 2.0 * np.pi
# Corner signs (front-left, rear-left, rear-right, front-right) along length and width.
_SX = np.array([1.0, -1.0, -1.0, 1.0])
_SY = np.array([1.0, 1.0, -1.0, -1.0])


def _wrap(a: np.ndarray) -> np.ndarray:
    """Wrap to [-pi, pi] (rint-based: several times faster than a modulo on small arrays)."""
    return a - _TWO_PI * np.rint(a * (1.0 / _TWO_PI))


def _extent(
    x: np.ndarray, y: np.ndarray, yaw: np.ndarray, hl: np.ndarray, hw: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Angular interval (lo, hi) of boxes seen from the origin, and their centre distances."""
    theta = np.arctan2(y, x)
    d = np.hypot(x, y)
    # Corners in line-of-sight coordinates (along, across), so angles need no wrapping.
    alpha = yaw - theta
    ca, sa = np.cos(alpha), np.sin(alpha)
    along = d[:, None] + (hl * ca)[:, None] * _SX - (hw * sa)[:, None] * _SY
    across = (hl * sa)[:, None] * _SX + (hw * ca)[:, None] * _SY
    rel = np.arctan2(across, along)
    return theta + rel.min(axis=1), theta + rel.max(axis=1), d


def angular_extent(xy: np.ndarray, yaw: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    """(N, 2) angular interval [lo, hi] of each box as seen from the origin (hi - lo < 2 pi).

    ``lo`` may be below -pi (or ``hi`` above pi) when a box straddles the -x axis;
    ``hi - lo`` is the box's angular width. Boxes containing the origin are not meaningful.
    """
    lo, hi, _ = _extent(xy[:, 0], xy[:, 1], yaw, 0.5 * length, 0.5 * width)
    return np.stack([lo, hi], axis=1)


def ray_box_entry(
    ray_c: np.ndarray,
    ray_s: np.ndarray,
    bx: np.ndarray,
    by: np.ndarray,
    yaw_c: np.ndarray,
    yaw_s: np.ndarray,
    half_len: np.ndarray,
    half_wid: np.ndarray,
) -> np.ndarray:
    """Distance along unit rays from the origin at which they enter boxes (inf = miss), broadcast.

    All arguments broadcast together (e.g. rays ``(R, 1)`` against boxes ``(1, B)`` for
    every pair, or equal shapes for given pairs). A ray starting inside a box enters it at 0.

    Args:
        ray_c, ray_s: cosine and sine of the ray directions.
        bx, by: box centres.
        yaw_c, yaw_s: cosine and sine of box headings.
        half_len, half_wid: half extents.
    """
    # Ray origin and direction in each box's own frame (slab test against an axis-aligned box).
    ox = -(yaw_c * bx + yaw_s * by)
    oy = yaw_s * bx - yaw_c * by
    dx = ray_c * yaw_c + ray_s * yaw_s
    dy = ray_s * yaw_c - ray_c * yaw_s
    # A ray parallel to a slab gives +-inf (or nan when exactly on its edge, a measure-zero case):
    # fmin/fmax skip nan, so such a slab simply does not constrain the ray.
    with np.errstate(divide="ignore", invalid="ignore"):
        ix = 1.0 / dx
        iy = 1.0 / dy
        tx1 = (-half_len - ox) * ix
        tx2 = (half_len - ox) * ix
        ty1 = (-half_wid - oy) * iy
        ty2 = (half_wid - oy) * iy
    tnear = np.fmax(np.fmin(tx1, tx2), np.fmin(ty1, ty2))
    tfar = np.fmin(np.fmax(tx1, tx2), np.fmax(ty1, ty2))
    np.maximum(tnear, 0.0, out=tnear)
    tnear[tfar < tnear] = np.inf
    return tnear


def ray_segment_hit(ray_c: np.ndarray, ray_s: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """(R, E) distance along each unit ray from the origin to each segment (inf = miss).

    Args:
        ray_c, ray_s: (R,) ray direction cosines / sines.
        seg: (E, 4) segments ``x0, y0, x1, y1`` in the sensor frame.
    """
    px, py = seg[:, 0], seg[:, 1]
    ex, ey = seg[:, 2] - px, seg[:, 3] - py
    # Solve t * d = p + u * e for t (along the ray) and u in [0, 1] (along the segment).
    denom = np.outer(ray_c, ey) - np.outer(ray_s, ex)
    parallel = np.abs(denom) < _TINY
    denom[parallel] = _TINY
    t = (px * ey - py * ex) / denom
    u = (np.outer(ray_s, px) - np.outer(ray_c, py)) / denom
    miss = parallel | (t < 0.0) | (u < 0.0) | (u > 1.0)
    t[miss] = np.inf
    return t


def polygon_segments(polygons: tuple[np.ndarray, ...]) -> np.ndarray:
    """(E, 4) closed-polygon edges ``x0, y0, x1, y1`` (world frame) of occluder polygons.

    Raises:
        ValueError: a polygon is not an (M, 2) array with M >= 2.
    """
    segs = []
    for i, poly in enumerate(polygons):
        p = np.asarray(poly, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 2:
            raise ValueError(f"occluder {i} must be an (M>=2, 2) polygon, got shape {p.shape}")
        segs.append(np.concatenate([p, np.roll(p, -1, axis=0)], axis=1))
    return np.concatenate(segs) if segs else np.zeros((0, 4))


def segments_in_frame(seg_world: np.ndarray, pose: Pose, range_m: float) -> np.ndarray:
    """World segments into the frame of ``pose``, keeping those that come within ``range_m``."""
    if seg_world.shape[0] == 0:
        return seg_world
    a = world_to_local_xy(seg_world[:, 0:2], pose)
    b = world_to_local_xy(seg_world[:, 2:4], pose)
    e = b - a
    # Distance from the origin to each segment.
    u = np.clip(-(a * e).sum(axis=1) / np.maximum((e * e).sum(axis=1), _TINY), 0.0, 1.0)
    closest = a + u[:, None] * e
    keep = (closest * closest).sum(axis=1) <= range_m * range_m
    return np.concatenate([a[keep], b[keep]], axis=1)


def visible_fraction(
    xy: np.ndarray,
    yaw: np.ndarray,
    length: np.ndarray,
    width: np.ndarray,
    targets: np.ndarray,
    n_rays: int = 7,
    segments: np.ndarray | None = None,
) -> np.ndarray:
    """Visible fraction in [0, 1] of each target box, seen from the origin.

    Only (target, box) pairs whose angular extents overlap and where the box can be
    nearer are ray-tested, so the cost grows with the number of real occlusions.

    Args:
        xy, yaw, length, width: (B,) boxes (sensor frame) that can occlude; targets are among them.
        targets: (T,) indices into the boxes of the objects to evaluate. A box never occludes itself.
        n_rays: rays per target, spread evenly over its angular extent.
        segments: optional (E, 4) static occluder segments in the sensor frame.

    Returns:
        (T,) fraction of each target's rays that reach it unblocked (multiples of 1/n_rays).
    """
    targets = np.asarray(targets, dtype=np.intp)
    n_t = targets.shape[0]
    if n_t == 0:
        return np.zeros(0)
    kernels = _kernels_for(xy, yaw, length, width)
    if kernels is not None:
        starts = np.array([0, xy.shape[0]], dtype=np.intp)
        seg = [segments] if segments is not None else None
        return _visible_fraction_compiled(
            kernels, xy, yaw, length, width, starts, targets, np.zeros(n_t, np.intp), n_rays, seg
        )
    x, y, hl, hw, lo, hi, dist, cen, half, rad = _boxes(xy, yaw, length, width)
    # Candidate occluders per target: angular overlap, and nearest point nearer than the target's farthest.
    ct, ht = cen[targets], half[targets]
    overlap = np.abs(_wrap(ct[:, None] - cen)) < ht[:, None] + half
    overlap &= dist - rad < (dist + rad)[targets, None]
    overlap[np.arange(n_t), targets] = False
    pt, pb = np.nonzero(overlap)
    blocked, own, rc, rs = _rays_blocked(x, y, yaw, hl, hw, lo, hi, targets, pt, pb, n_rays)
    if segments is not None and segments.shape[0]:
        blocked |= (ray_segment_hit(rc.reshape(-1), rs.reshape(-1), segments).min(axis=1) < own.reshape(-1)).reshape(
            n_t, n_rays
        )
    return 1.0 - np.add.reduce(blocked, axis=1) * (1.0 / n_rays)


def _boxes(xy: np.ndarray, yaw: np.ndarray, length: np.ndarray, width: np.ndarray) -> tuple[np.ndarray, ...]:
    """Every box's centre, half sizes and angular extent (occluders need it too, not only targets).

    Returns:
        ``(x, y, hl, hw, lo, hi, dist, cen, half, rad)``: centre, half length and width, angular extent
        ``[lo, hi]`` and centre distance (:func:`_extent`), the extent's centre and half width, and the
        box's circumradius.
    """
    x, y = xy[:, 0], xy[:, 1]
    hl, hw = 0.5 * length, 0.5 * width
    lo, hi, dist = _extent(x, y, yaw, hl, hw)
    return x, y, hl, hw, lo, hi, dist, 0.5 * (lo + hi), 0.5 * (hi - lo), np.hypot(hl, hw)


def _rays_blocked(
    x: np.ndarray,
    y: np.ndarray,
    yaw: np.ndarray,
    hl: np.ndarray,
    hw: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    targets: np.ndarray,
    pt: np.ndarray,
    pb: np.ndarray,
    n_rays: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Which of each target's rays a candidate occluder blocks, the rays' entry into the target, their directions.

    Args:
        x, y, yaw, hl, hw: (B,) boxes (centre, yaw, half length and width).
        lo, hi: (B,) angular extent of each box.
        targets: (T,) the evaluated boxes.
        pt, pb: candidate (target index into ``targets``, occluding box) pairs.
        n_rays: rays per target, spread evenly over its angular extent.

    Returns:
        ``(blocked (T, K) bool, own (T, K) entry distance into the target, cos (T, K), sin (T, K))``.
    """
    n_t = targets.shape[0]
    rc, rs = _ray_directions(lo, hi, targets, n_rays)
    # One slab test for each target's rays against itself (first T rows) and against its candidate occluders.
    ray_t = np.concatenate([np.arange(n_t), pt])
    box = np.concatenate([targets, pb])
    bp = np.column_stack([x, y, np.cos(yaw), np.sin(yaw), hl, hw])[box]
    ent = ray_box_entry(rc[ray_t], rs[ray_t], bp[:, 0:1], bp[:, 1:2], bp[:, 2:3], bp[:, 3:4], bp[:, 4:5], bp[:, 5:6])
    own = ent[:n_t]  # (T, K)
    blocked = np.zeros(n_t * n_rays, bool)
    if pt.shape[0]:
        blocked[(pt[:, None] * n_rays + np.arange(n_rays))[ent[n_t:] < own[pt]]] = True
    return blocked.reshape(n_t, n_rays), own, rc, rs


def _kernels_for(*arrays: np.ndarray) -> ModuleType | None:
    """The compiled kernels where the boxes are float64 arrays (the dtype they are compiled for), else None."""
    kernels = perception_kernels()
    if kernels is None or not all(isinstance(a, np.ndarray) and a.dtype == np.float64 for a in arrays):
        return None
    return kernels


def _ray_directions(lo: np.ndarray, hi: np.ndarray, targets: np.ndarray, n_rays: int) -> tuple[np.ndarray, np.ndarray]:
    """(T, K) cosines and sines of each target's rays, spread evenly over its angular extent."""
    lt = lo[targets]
    ang = lt[:, None] + (hi[targets] - lt)[:, None] * ((np.arange(n_rays) + 0.5) / n_rays)  # (T, K)
    return np.cos(ang), np.sin(ang)


def _visible_fraction_compiled(
    kernels: ModuleType,
    xy: np.ndarray,
    yaw: np.ndarray,
    length: np.ndarray,
    width: np.ndarray,
    starts: np.ndarray,
    targets: np.ndarray,
    target_group: np.ndarray,
    n_rays: int,
    segments: list[np.ndarray | None] | None,
) -> np.ndarray:
    """:func:`visible_fraction_grouped` on the compiled kernels (the same bits): the corners, extents, candidate
    pairs and ray tests compiled; arctan2, hypot, cos and sin in numpy, the static segments too."""
    n_t, n_b = targets.shape[0], xy.shape[0]
    x, y = xy[:, 0], xy[:, 1]
    hl, hw = 0.5 * length, 0.5 * width
    # As _extent: corners in line-of-sight coordinates, so angles need no wrapping.
    theta = np.arctan2(y, x)
    dist = np.hypot(x, y)
    alpha = yaw - theta
    along, across = np.empty((n_b, 4)), np.empty((n_b, 4))
    kernels.corners(dist, hl, hw, np.cos(alpha), np.sin(alpha), along, across)
    rel = np.arctan2(across, along)
    lo, hi, cen, half = np.empty(n_b), np.empty(n_b), np.empty(n_b), np.empty(n_b)
    ang = np.empty((n_t, n_rays))
    kernels.extents(theta, rel, targets, lo, hi, cen, half, ang)
    rc, rs = np.cos(ang), np.sin(ang)
    blocked = np.zeros((n_t, n_rays), bool)
    own = np.empty((n_t, n_rays))
    vis = np.empty(n_t)
    kernels.rays_blocked(
        x, y, np.cos(yaw), np.sin(yaw), hl, hw, cen, half, dist, np.hypot(hl, hw), starts, targets, target_group,
        rc, rs, blocked, own, vis,
    )  # fmt: skip
    if segments is None or all(s is None or not s.shape[0] for s in segments):
        return vis
    _segments_block(segments, target_group, rc, rs, own, blocked)
    return 1.0 - np.add.reduce(blocked, axis=1) * (1.0 / n_rays)


def _segments_block(
    segments: list[np.ndarray | None],
    target_group: np.ndarray,
    rc: np.ndarray,
    rs: np.ndarray,
    own: np.ndarray,
    blocked: np.ndarray,
) -> None:
    """Mark in ``blocked`` (T, K) the rays a static segment of their scene crosses before the target."""
    n_rays = rc.shape[1]
    bounds = np.searchsorted(target_group, np.arange(len(segments) + 1))
    for g, seg in enumerate(segments):
        a, b = int(bounds[g]), int(bounds[g + 1])
        if seg is None or not seg.shape[0] or a == b:
            continue
        hit = ray_segment_hit(rc[a:b].reshape(-1), rs[a:b].reshape(-1), seg).min(axis=1)
        blocked[a:b] |= (hit < own[a:b].reshape(-1)).reshape(b - a, n_rays)


def visible_fraction_grouped(
    xy: np.ndarray,
    yaw: np.ndarray,
    length: np.ndarray,
    width: np.ndarray,
    starts: np.ndarray,
    targets: np.ndarray,
    target_group: np.ndarray,
    n_rays: int = 7,
    segments: list[np.ndarray | None] | None = None,
) -> np.ndarray:
    """:func:`visible_fraction` of several independent scenes (one per sensor) in one pass.

    Scene ``g`` is the boxes ``starts[g]:starts[g + 1]``, each in its own sensor's frame; a box
    occludes only targets of its own scene. The result equals, bit for bit, one
    :func:`visible_fraction` call per scene (the same pairs are tested with the same arithmetic).

    Args:
        xy, yaw, length, width: (B,) boxes of every scene, scene after scene.
        starts: (G + 1,) first box of each scene, then B.
        targets: (T,) indices into the boxes of the objects to evaluate, grouped by scene in scene order.
        target_group: (T,) scene of each target (non-decreasing).
        n_rays: rays per target, spread evenly over its angular extent.
        segments: optional per scene (E, 4) static occluder segments in its sensor frame (or None).

    Returns:
        (T,) fraction of each target's rays that reach it unblocked (multiples of 1/n_rays).
    """
    targets = np.asarray(targets, dtype=np.intp)
    n_t = targets.shape[0]
    if n_t == 0:
        return np.zeros(0)
    kernels = _kernels_for(xy, yaw, length, width)
    if kernels is not None:
        return _visible_fraction_compiled(
            kernels,
            xy,
            yaw,
            length,
            width,
            np.asarray(starts, dtype=np.intp),
            targets,
            np.asarray(target_group, dtype=np.intp),
            n_rays,
            segments,
        )
    x, y, hl, hw, lo, hi, dist, cen, half, rad = _boxes(xy, yaw, length, width)
    # Every (target, box of its scene) pair, target-major: the entries of visible_fraction's overlap matrices.
    nb = (starts[1:] - starts[:-1])[target_group]
    pair_t = np.repeat(np.arange(n_t), nb)
    first = np.cumsum(nb) - nb
    pair_b = np.arange(pair_t.shape[0]) - (first - starts[target_group])[pair_t]
    ov = np.abs(_wrap(cen[targets][pair_t] - cen[pair_b])) < half[targets][pair_t] + half[pair_b]
    ov &= (dist - rad)[pair_b] < (dist + rad)[targets][pair_t]
    ov &= pair_b != targets[pair_t]
    sel = np.flatnonzero(ov)
    pt, pb = pair_t[sel], pair_b[sel]
    blocked, own, rc, rs = _rays_blocked(x, y, yaw, hl, hw, lo, hi, targets, pt, pb, n_rays)
    if segments is not None:
        _segments_block(segments, target_group, rc, rs, own, blocked)
    return 1.0 - np.add.reduce(blocked, axis=1) * (1.0 / n_rays)
