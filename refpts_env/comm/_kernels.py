"""Compiled (numba) record kernels of the compact layout: the per-message hot path of the codec.

Imported lazily by :mod:`refpts_env.comm.layouts` (importing ``refpts_env`` does not load numba); when
numba is missing the layouts fall back to their numpy implementation, which produces the same bytes,
arrays and errors (``tests/test_codec_kernels.py`` checks that). Every constant (steps, bounds, units)
comes in as an argument from the layout (:class:`~refpts_env.comm.layouts.RecordPlan`), so the on-disk
cache can never hold stale values. Few array arguments: each costs about 0.1 us of the dispatcher's
unboxing per call, on a path called once per message and receiver.

Floating point is the numpy path's, operation by operation: one IEEE product per value, round half to
even (``np.rint``), comparisons; no fused or reordered arithmetic (numba's default, no fastmath). The
decoder computes the products the numpy path reads from its lookup tables (score and yaw of each code),
each the same single product of the same two float64 values as the table's entry.
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: Bits of :func:`unpack_compact`'s result, in the order the checks are reported.
BAD_CODE = 1  # a position/velocity code -32768 (reserved)
BAD_META = 2  # confidence > 100, class >= 7 or reserved bits set
BAD_YAW = 4  # yaw code >= 3600


@njit(cache=True, error_model="numpy")
def _put_u16(out: np.ndarray, o: int, v: int) -> None:  # pragma: no cover - compiled
    out[o] = v & 0xFF
    out[o + 1] = (v >> 8) & 0xFF


@njit(cache=True, error_model="numpy")
def pack_compact(
    pos: np.ndarray,
    vel: np.ndarray,
    size: np.ndarray,
    yaw: np.ndarray,
    score: np.ndarray,
    cls: np.ndarray,
    bounds: np.ndarray,
    bpo: int,
    out: np.ndarray,
) -> bool:  # pragma: no cover - compiled
    """Pack compact records into ``out`` (uint8, ``n * bpo``, value bytes of each record); False if any
    value is out of range or NaN (``out`` is then garbage).

    Columns of ``bounds`` (rows: scale, lo, hi): position [+ velocity], confidence, [size l, w, h,] class,
    [yaw] (see ``CompactLayout._plan_bounds``): each value is scaled, rounded (all but the yaw) and
    checked against its inclusive bounds, as the numpy path does for the whole matrix at once. Their count
    says which fields the records carry (no flag arguments: each costs the dispatcher a boxed bool): 5 / 7
    without size (position / + velocity), 9 / 11 with size.
    """
    scale, lo, hi = bounds[0], bounds[1], bounds[2]
    n = pos.shape[0]
    has_size = bounds.shape[1] >= 9
    m = bounds.shape[1] - 6 if has_size else bounds.shape[1] - 2
    c_cls = m + 4 if has_size else m + 1
    for i in range(n):
        o = i * bpo
        for j in range(m):
            x = pos[i, j] if j < 3 else vel[i, j - 3]
            v = np.rint(x * scale[j])
            if not (lo[j] <= v <= hi[j]):
                return False
            _put_u16(out, o, np.int64(v))  # two's complement of the int16 code
            o += 2
        conf = np.rint(score[i] * scale[m])
        k = np.rint(cls[i] * scale[c_cls])
        if not (lo[m] <= conf <= hi[m]) or not (lo[c_cls] <= k <= hi[c_cls]):
            return False
        _put_u16(out, o, np.int64(conf) + np.int64(k))  # confidence | class << 7
        o += 2
        if has_size:
            for j in range(3):
                v = np.rint(size[i, j] * scale[m + 1 + j])
                if not (lo[m + 1 + j] <= v <= hi[m + 1 + j]):
                    return False
                out[o + j] = np.int64(v)
            ydeg = yaw[i] * scale[m + 5]
            if not (lo[m + 5] <= ydeg <= hi[m + 5]):
                return False
            _put_u16(out, o + 3, np.int64(np.rint(ydeg)) % 3600)  # |code| < 1e15: exact; Python's modulo
    return True


@njit(cache=True, error_model="numpy")
def encodable_compact(
    pos: np.ndarray,
    vel: np.ndarray,
    size: np.ndarray,
    yaw: np.ndarray,
    score: np.ndarray,
    cls: np.ndarray,
    has_vel: bool,
    has_size: bool,
    step: float,
    size_step: float,
    score_step: float,
    code_max: float,
    n_classes: int,
    out: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """``CompactLayout.encodable`` without queries: ``out[i]`` (bool) whether row ``i`` is encodable.

    The numpy path's per-row test, value by value: finite, and ``rint(x / step)`` within the field's
    bounds (the same IEEE division and round half to even); the yaw only finite; the class code in
    ``[0, n_classes)``. ``step`` is the position step (the velocity's is the same).
    """
    for i in range(pos.shape[0]):
        ok = True
        for j in range(3):
            x = pos[i, j]
            if not np.isfinite(x) or not abs(np.rint(x / step)) <= code_max:
                ok = False
        if has_vel:
            for j in range(2):
                x = vel[i, j]
                if not np.isfinite(x) or not abs(np.rint(x / step)) <= code_max:
                    ok = False
        if has_size:
            for j in range(3):
                x = size[i, j]
                c = np.rint(x / size_step)
                if not np.isfinite(x) or not (c >= 0.0 and c <= 255.0):
                    ok = False
            if not np.isfinite(yaw[i]):
                ok = False
        x = score[i]
        c = np.rint(x / score_step)
        if not np.isfinite(x) or not (c >= 0.0 and c <= 100.0):
            ok = False
        k = cls[i]
        if not (k >= 0 and k < n_classes):
            ok = False
        out[i] = ok


@njit(cache=True, error_model="numpy")
def unpack_compact(
    buf: bytes,
    base: int,
    bpo: int,
    step: float,
    size_step: float,
    score_step: float,
    yaw_unit: float,
    max_meta: int,
    yaw_codes: int,
    sender: int,
    scaled: np.ndarray,
    size: np.ndarray,
    vals: np.ndarray,
    ints: np.ndarray,
    gt_id: np.ndarray,
) -> int:  # pragma: no cover - compiled
    """Decode the values of ``scaled.shape[0]`` compact records at byte ``base`` of ``buf`` (bytes or a
    uint8 array); return the ``BAD_*`` bits of the checks that failed (0: all valid).

    Outputs: ``scaled`` (position [+ velocity] codes times ``step``), ``size`` (l, w, h codes times
    ``size_step``; zero rows: no size), the rows of ``vals`` (3, n): yaw (the code wrapped to
    (-yaw_codes/2, yaw_codes/2], times ``yaw_unit``; 0.0 without size), score (confidence times
    ``score_step``) and age (0.0), the rows of ``ints`` (2, n): class (meta word >> 7) and source
    (``sender``), and ``gt_id`` (-1). A meta word is valid iff its confidence is at most 100 and the word is
    below ``max_meta`` (a known class, no reserved bit); a yaw code iff it is below ``yaw_codes``.
    """
    n, m = scaled.shape
    has_size = size.shape[0] == n
    half = yaw_codes // 2
    bad = 0
    for i in range(n):
        o = base + i * bpo
        for j in range(m):
            c = np.int64(buf[o]) | (np.int64(buf[o + 1]) << 8)
            if c >= 32768:
                c -= 65536
            if c == -32768:
                bad |= BAD_CODE
            scaled[i, j] = np.float64(c) * step
            o += 2
        meta = np.int64(buf[o]) | (np.int64(buf[o + 1]) << 8)
        o += 2
        conf = meta & 0x7F
        if conf > 100 or meta >= max_meta:
            bad |= BAD_META
        vals[1, i] = np.float64(conf) * score_step
        ints[0, i] = meta >> 7
        if has_size:
            for j in range(3):
                size[i, j] = np.float64(buf[o + j]) * size_step
            code = np.int64(buf[o + 3]) | (np.int64(buf[o + 4]) << 8)
            if code >= yaw_codes:
                bad |= BAD_YAW
            vals[0, i] = np.float64(code - yaw_codes if code > half else code) * yaw_unit
        else:
            vals[0, i] = 0.0
        vals[2, i] = 0.0
        ints[1, i] = sender
        gt_id[i] = -1
    return bad
