"""Object-record layouts of the wire format: one strategy object per layout, one registry of them.

A :class:`RecordLayout` says everything in which layouts differ: the byte offsets of each field in one
object record (:meth:`~RecordLayout.record_format`), how records are packed (with the range check) and
unpacked (with validation), which rows it can encode, and which wire types its queries may use. The
codec picks one from :data:`LAYOUTS` by ``CodecConfig.layout`` when encoding, and by the packet's layout
code (:data:`LAYOUT_BY_CODE`) when decoding. Queries (``D`` values per record, last in the record) are
handled alike by every layout.

Layout ``"paper"`` (code 0; reproduces the paper's Table 4 exactly): per object position 3 x float32
(12 B), + velocity 2 x float32 (8 B), + size l/w/h 3 x float32 (12 B), + queries D x float32. 900 objects
cost 10,800 / 18,000 / 21,600 / 28,800 B plus headers. Score, class and yaw are NOT carried: they decode
as score 1.0, class CAR, yaw 0. Decoded ranges: finite, ``|pos| <= 1e4`` m, ``|vel| <= 1e3`` m/s, size in
[0, 100] m.

Layout ``"compact"`` (code 1; ETSI CPM resolutions, smaller than CPM's UPER encoding): x, y, z as int16
at 0.01 m (+-327.67 m, relative to the sender), a 16-bit word with confidence (7 bits, 0-100 %) and class
(4 bits, :class:`ObjectClass`), + velocity vx, vy int16 at 0.01 m/s (+-327.67 m/s), + size l, w, h uint8
at 0.1 m (0-25.5 m) and yaw uint16 at 0.1 deg (0-359.9), + queries float16 (or float32,
``CodecConfig.query_dtype``). Bytes per object: 8 / 12 / 13 / 17 (CPM UPER: about 13 / 18.8 / 17.9 /
23.6). Round trips are exact to half a quantization step; float16 queries to a relative 2**-11 (values
beyond +-65504 are refused).

Speed: each :class:`RecordFormat` carries a :class:`RecordPlan` (a structured dtype of the record and the
per-column scale and bounds), so a message is packed and checked in one pass, with the detailed error
computed only when that check fails. Compact records are packed and unpacked by the compiled kernels of
:mod:`refpts_env.comm._kernels` when numba is installed, by numpy otherwise: the same bytes, arrays and
errors either way (``tests/test_codec_kernels.py``).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from types import MappingProxyType, ModuleType
from typing import ClassVar

import numpy as np

from refpts_env.comm.message import Fields, MessageError
from refpts_env.kernels import codec_kernels
from refpts_env.types import ObjectClass, ObjectSet

# Compact layout resolutions.
POS_STEP = 0.01  # m
VEL_STEP = 0.01  # m/s
SIZE_STEP = 0.1  # m
YAW_STEP_DEG = 0.1  # degrees
SCORE_STEP = 0.01
_I16_MAX = 32767  # -32768 is reserved (invalid) so ranges are symmetric
_YAW_CODES = 3600
_N_CLASSES = len(ObjectClass)

# Paper layout sanity limits (float32 values).
PAPER_POS_LIMIT = 1.0e4
PAPER_VEL_LIMIT = 1.0e3
PAPER_SIZE_LIMIT = 100.0

#: Wire query dtypes by ``CodecConfig.query_dtype`` name, and back.
QUERY_DTYPES: Mapping[str, str] = MappingProxyType({"float16": "<f2", "float32": "<f4"})
_QUERY_DTYPE_NAMES = {v: k for k, v in QUERY_DTYPES.items()}


#: Radians per compact yaw code (0.1 degree).
_YAW_UNIT = math.pi / 1800.0


def _yaw_table() -> np.ndarray:
    # Exact integer wrap of the code, then one multiplication: not the same floats as wrap_angle(code * step).
    codes = np.arange(_YAW_CODES)
    table = np.where(codes > _YAW_CODES // 2, codes - _YAW_CODES, codes) * _YAW_UNIT  # (-pi, pi]
    table.flags.writeable = False
    return table


#: Decoded yaw (radians, (-pi, pi]) of each compact yaw code (a read-only constant).
_YAW_OF_CODE = _yaw_table()


def _meta_tables() -> tuple[np.ndarray, np.ndarray]:
    # The same u16 -> float64 product as ``(meta & 0x7F) * SCORE_STEP``, once per code instead of per record.
    # Words with a confidence > 100, a class >= 7 or reserved bits set decode to +inf: a valid score is
    # at most 100 * SCORE_STEP == 1.0, so one max over the decoded scores checks every meta word.
    meta = np.arange(1 << 16, dtype=np.uint16)
    score = (meta & 0x7F) * SCORE_STEP
    score[((meta & 0x7F) > 100) | (meta >= _N_CLASSES << 7)] = np.inf
    cls = (meta >> 7).astype(np.int16)
    score.flags.writeable = False
    cls.flags.writeable = False
    return score, cls


#: Decoded score (+inf: invalid word) and class of each compact meta word (read-only constants).
_SCORE_OF_META, _CLS_OF_META = _meta_tables()
#: Largest float below 1e15: ``|ydeg| < 1e15`` as an inclusive bound.
_YAW_DEG_MAX = float(np.nextafter(1e15, 0.0))
_U8 = np.dtype("u1")
_I16 = np.dtype("<i2")
_U16 = np.dtype("<u2")
_F32 = np.dtype("<f4")
_I64 = np.dtype(np.int64)


#: The compiled record kernels (:mod:`refpts_env.comm._kernels`), or None without numba (numpy path): the
#: cached loader itself (no wrapper frame), looked up by name at each call so tests can switch it off.
_kernels = codec_kernels


_new_object = object.__new__
_empty = np.empty
#: Position and velocity columns of the decoder's (n, 5) value block (index tuples built once).
_POS_COLS = (slice(None), slice(None, 3))
_VEL_COLS = (slice(None), slice(3, None))
#: The ``size`` argument of ``unpack_compact`` for records without size (zero rows: none to write).
_NO_SIZE = np.empty((0, 3))


def _canonical_set(arrays: dict[str, np.ndarray | None]) -> ObjectSet:
    """``ObjectSet.from_canonical(arrays)`` for ``arrays`` holding every field in declaration order: the same
    instance state, set in one dict update instead of one frozen-dataclass setattr per field."""
    obj = _new_object(ObjectSet)
    obj.__dict__.update(arrays)
    return obj


def _decode_queries(buf: bytes, base: int, fmt: RecordFormat, n: int) -> np.ndarray:
    """The float32 queries of ``n`` records of ``fmt`` (which has queries) at byte ``base`` of ``buf``.

    Raises:
        MessageError: ``non_finite`` on a NaN/inf query value.
    """
    rec = np.frombuffer(buf, fmt.plan.dtype, n, base)  # type: ignore[union-attr]
    with np.errstate(all="ignore"):  # NaN payloads (even signalling ones) are reported, not warned
        query = rec["query"].astype(np.float32)
        if not np.isfinite(query).all():
            raise MessageError("non_finite", "NaN/inf in a query")
    return query


def _raise_bad_codes(bad: int, kernels: ModuleType) -> None:
    """Raise the numpy path's error for ``unpack_compact``'s ``BAD_*`` bits ``bad`` (nonzero), in its order."""
    if bad & kernels.BAD_CODE:
        raise MessageError("out_of_range", "position/velocity code -32768 is reserved")
    if bad & kernels.BAD_META:
        raise MessageError("out_of_range", "confidence > 100, unknown class code, or reserved bits set")
    raise MessageError("out_of_range", "yaw code >= 3600")


def _frozen(values: list[float]) -> np.ndarray:
    a = np.array(values, dtype=np.float64)
    a.flags.writeable = False
    return a


#: Meta words from this one on are invalid (class code >= 7, or a reserved bit set).
_MAX_META = _N_CLASSES << 7


@dataclass(frozen=True, eq=False)
class RecordPlan:
    """Precompiled numpy view of one record format: what the vectorized pack/unpack paths need.

    Attributes:
        dtype: structured dtype of one record (``itemsize == bpo``), one field per group of wire values
            (compact: ``"iv"`` int16 position [+ velocity], ``"meta"``, ``"size"``, ``"yaw"``, and ``"im"``,
            the int16 block of position [+ velocity] and meta, overlapping them, for packing; paper:
            ``"vals"`` float32; both: ``"query"``).
        scale: compact: factor per packed column (see ``CompactLayout._pack``); paper: None.
        lo, hi: inclusive bounds per packed column (compact, after scaling and rounding) or per float32
            value (paper): a row is encodable / decodable iff every value lies within them.
        bounds: compact: the rows ``scale``, ``lo``, ``hi`` in one read-only (3, columns) array (one
            argument of the pack kernel); paper: None.
    """

    dtype: np.dtype
    scale: np.ndarray | None
    lo: np.ndarray
    hi: np.ndarray
    bounds: np.ndarray | None = None


@dataclass(frozen=True)
class RecordFormat:
    """Byte offsets of each field inside one object record (-1 when absent; views are strided over records).

    Attributes:
        bpo: bytes per object record.
        vel_off, meta_off, size_off, yaw_off, q_off: field offsets (``meta``/``yaw``: compact only).
        q_dtype: wire dtype of the queries (``"<f2"`` / ``"<f4"``; ``""`` without queries).
        qdim: query dimension D (0 without queries).
        plan: the layout's precompiled numpy view of this format (not part of equality).
    """

    bpo: int
    vel_off: int
    meta_off: int
    size_off: int
    yaw_off: int
    q_off: int
    q_dtype: str
    qdim: int
    plan: RecordPlan | None = field(default=None, compare=False, repr=False)


class RecordLayout(ABC):
    """How one layout lays out, packs, checks and unpacks object records (stateless; shared by all codecs).

    Attributes:
        name: the layout's ``CodecConfig.layout`` name.
        code: its layout code in the packet header (low nibble of byte 2).
        query_dtypes: wire query dtypes a packet of this layout may carry.
    """

    name: ClassVar[str]
    code: ClassVar[int]
    query_dtypes: ClassVar[tuple[str, ...]]
    _ranges: ClassVar[Mapping[str, str]]  # each field's range in words, for error messages

    # ------------------------------------------------------------------ format

    @abstractmethod
    def wire_query_dtype(self, query_dtype: str) -> str:
        """The wire dtype of queries an encoder configured with ``CodecConfig.query_dtype`` uses."""

    @abstractmethod
    def _value_format(self, vel: bool, size: bool) -> tuple[int, int, int, int, int]:
        """(bytes before the queries, vel_off, meta_off, size_off, yaw_off) of a record."""

    def record_format(self, fields: int, qdim: int, q_dtype: str) -> RecordFormat:
        """The record format for ``fields`` with ``qdim`` queries of wire dtype ``q_dtype`` (only with QUERY)."""
        off, vel_off, meta_off, size_off, yaw_off = self._value_format(
            bool(fields & Fields.VEL), bool(fields & Fields.SIZE)
        )
        query = bool(fields & Fields.QUERY)
        q_off = off if query else -1
        off += qdim * np.dtype(q_dtype).itemsize if query else 0
        fmt = RecordFormat(off, vel_off, meta_off, size_off, yaw_off, q_off, q_dtype if query else "", qdim)
        names, formats, offsets = self._plan_fields(fmt)
        if query:
            names, formats, offsets = [*names, "query"], [*formats, (np.dtype(q_dtype), (qdim,))], [*offsets, q_off]
        dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": off})
        scale, lo, hi = self._plan_bounds(fmt)
        bounds = None
        if scale is not None:
            bounds = np.stack([scale, lo, hi])
            bounds.flags.writeable = False
        return replace(fmt, plan=RecordPlan(dtype, scale, lo, hi, bounds))

    @abstractmethod
    def _plan_fields(self, fmt: RecordFormat) -> tuple[list[str], list[object], list[int]]:
        """(names, formats, offsets) of the structured record dtype's value fields (queries apart)."""

    @abstractmethod
    def _plan_bounds(self, fmt: RecordFormat) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
        """(scale, lo, hi) of :class:`RecordPlan` for ``fmt``."""

    def query_dtype_text(self) -> str:
        """The query types allowed, in words (for error messages)."""
        return " or ".join(_QUERY_DTYPE_NAMES[d] for d in self.query_dtypes)

    # ------------------------------------------------------------------ encode

    def encode_records(self, objs: ObjectSet, fields: Fields, fmt: RecordFormat) -> bytes:
        """Quantize and pack all records of ``objs``: a cheap combined range check, diagnosis only on failure.

        Raises:
            MessageError: ``non_finite`` / ``out_of_range`` naming the first offending field and row.
        """
        n = len(objs)
        if n == 0:
            return b""
        out, ok = self._pack(objs, fmt, n)
        if ok and fmt.q_off >= 0:
            with np.errstate(invalid="ignore", over="ignore"):  # float16 overflow is reported, not warned
                q = objs.query.astype(fmt.q_dtype)  # type: ignore[union-attr]
            ok = bool(np.isfinite(q).all())
            out["query"] = q  # type: ignore[index]
        if not ok:
            self.diagnose(objs, fields, fmt.q_dtype)
            raise MessageError("out_of_range", "objects outside the layout's range")  # unreachable in practice
        return out.tobytes()  # type: ignore[union-attr]

    @abstractmethod
    def _pack(self, objs: ObjectSet, fmt: RecordFormat, n: int) -> tuple[np.ndarray | None, bool]:
        """Pack the values of ``n >= 1`` objects; return (records, all in range). NaN, overflow and
        out-of-range values are reported through the flag, never warned.

        ``records.tobytes()`` is the packed records (anything when not all in range); when the format has
        queries, ``records`` must be an array of ``fmt.plan.dtype`` (the queries are written into it afterwards).
        """

    # ------------------------------------------------------------------ decode

    def decode_records(self, buf: bytes, base: int, fmt: RecordFormat, n: int, sender: int) -> ObjectSet:
        """Values of ``n`` contiguous records starting at byte ``base`` of ``buf``, range-checked.

        Decoded objects carry ``source = sender``, ``gt_id = -1``, ``age = 0``; fields not carried are zero.

        Raises:
            MessageError: ``non_finite`` / ``out_of_range`` on a bad value.
        """
        if n == 0:  # heartbeat
            return ObjectSet.empty(query_dim=fmt.qdim if fmt.q_off >= 0 else None)
        pos, vel, size, yaw, score, cls = self._unpack(buf, base, fmt, n)
        query = None if fmt.q_off < 0 else _decode_queries(buf, base, fmt, n)
        gt_id = np.empty(n, np.int64)
        gt_id.fill(-1)
        source = np.empty(n, np.int16)
        source.fill(sender)
        # _unpack returns ObjectSet's dtypes and shapes (float64 values, int16 classes): no re-validation.
        return _canonical_set(
            {
                "pos": pos,
                "vel": np.zeros((n, 2)) if vel is None else vel,
                "size": np.zeros((n, 3)) if size is None else size,
                "yaw": yaw,
                "score": score,
                "cls": cls,
                "query": query,
                "gt_id": gt_id,
                "source": source,
                "age": np.zeros(n),
            }
        )

    @abstractmethod
    def _unpack(
        self, buf: bytes, base: int, fmt: RecordFormat, n: int
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray, np.ndarray, np.ndarray]:
        """(pos, vel or None, size or None, yaw, score, cls) of ``n >= 1`` records at byte ``base`` of ``buf``,
        checked; no returned array may be a view of ``buf``."""

    # -------------------------------------------------------------- validation

    def encodable(self, objects: ObjectSet, fields: Fields, q_dtype: str) -> np.ndarray:
        """Boolean mask of rows this layout can encode (finite and within its ranges) for ``fields``."""
        n = len(objects)
        arrays = self._field_arrays(objects, fields)
        if n and all(name != "query" and self._bounds_ok(name, float(a.min()), float(a.max())) for name, a in arrays):
            # Every row passes (see _bounds_ok): the per-row masks would all be True.
            return np.ones(n, dtype=bool)
        ok = np.ones(n, dtype=bool)
        for name, arr in arrays:
            ok &= self._row_ok(name, arr, q_dtype)
        return ok

    def _bounds_ok(self, name: str, lo: float, hi: float) -> bool:
        """True only if every value of field ``name`` in ``[lo, hi]`` (its min and max) passes :meth:`_row_ok`.

        Each per-element test is a monotone map (scaling, rounding, float32 cast) followed by a
        comparison, so testing the extremes decides all elements exactly; NaN extremes fail every
        comparison (the caller then takes the per-row path). False means "not sure", never "bad".
        """
        return False

    def diagnose(self, objects: ObjectSet, fields: Fields, q_dtype: str) -> None:
        """Raise a MessageError naming the first field and row this layout cannot encode (if any)."""
        for name, arr in self._field_arrays(objects, fields):
            with np.errstate(invalid="ignore"):
                bad_fin = ~np.isfinite(arr).all(axis=1)
            if bad_fin.any():
                row = int(np.flatnonzero(bad_fin)[0])
                raise MessageError("non_finite", f"objects.{name} has a NaN/inf value at row {row}")
            bad = ~self._row_ok(name, arr, q_dtype)
            if bad.any():
                row = int(np.flatnonzero(bad)[0])
                raise MessageError(
                    "out_of_range",
                    f"objects.{name} at row {row} = {arr[row].tolist()} is outside the {self.name} range "
                    f"({self._range_text(name, q_dtype)})",
                )

    def _field_arrays(self, objects: ObjectSet, fields: Fields) -> list[tuple[str, np.ndarray]]:
        """(name, (N, k) array) of every value the layout carries for ``fields``, in checking order."""
        out = [("pos", objects.pos)]
        if fields & Fields.VEL:
            out.append(("vel", objects.vel))
        if fields & Fields.SIZE:
            out.append(("size", objects.size))
        out += self._extra_arrays(objects, fields)
        if fields & Fields.QUERY and objects.query is not None:
            out.append(("query", objects.query))
        return out

    def _extra_arrays(self, objects: ObjectSet, fields: Fields) -> list[tuple[str, np.ndarray]]:
        """Layout-specific values carried besides position, velocity, size and queries."""
        return []

    def _row_ok(self, name: str, a: np.ndarray, q_dtype: str) -> np.ndarray:
        with np.errstate(invalid="ignore", over="ignore"):
            fin = np.isfinite(a).all(axis=1)
            if name == "query":
                return fin & np.isfinite(a.astype(q_dtype)).all(axis=1)
            return fin & self._values_ok(name, a)

    @abstractmethod
    def _values_ok(self, name: str, a: np.ndarray) -> np.ndarray:
        """Rows of field ``name`` (not queries) within the layout's range (finiteness is checked apart)."""

    def _range_text(self, name: str, q_dtype: str) -> str:
        if name == "query":
            return "|q| <= 65504 (float16)" if q_dtype == "<f2" else "finite float32"
        return self._ranges.get(name, "finite")


class PaperLayout(RecordLayout):
    """float32 records: position [+ velocity] [+ size] [+ queries]; the paper's Table 4 sizes."""

    name = "paper"
    code = 0
    query_dtypes = ("<f4",)
    _ranges = MappingProxyType(
        {
            "pos": f"|x|,|y|,|z| <= {PAPER_POS_LIMIT:g} m",
            "vel": f"|v| <= {PAPER_VEL_LIMIT:g} m/s",
            "size": f"0 <= l,w,h <= {PAPER_SIZE_LIMIT:g} m",
        }
    )

    def wire_query_dtype(self, query_dtype: str) -> str:
        return "<f4"

    def _value_format(self, vel: bool, size: bool) -> tuple[int, int, int, int, int]:
        off = 12
        vel_off = off if vel else -1
        off += 8 if vel else 0
        size_off = off if size else -1
        off += 12 if size else 0
        return off, vel_off, -1, size_off, -1

    def _plan_fields(self, fmt: RecordFormat) -> tuple[list[str], list[object], list[int]]:
        return ["vals"], [(_F32, (self._n_values(fmt),))], [0]

    def _plan_bounds(self, fmt: RecordFormat) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
        lim = [PAPER_POS_LIMIT] * 3 + ([PAPER_VEL_LIMIT] * 2 if fmt.vel_off >= 0 else [])
        lo = [-v for v in lim] + ([0.0] * 3 if fmt.size_off >= 0 else [])
        hi = lim + ([PAPER_SIZE_LIMIT] * 3 if fmt.size_off >= 0 else [])
        return None, _frozen(lo), _frozen(hi)

    @staticmethod
    def _n_values(fmt: RecordFormat) -> int:
        return (fmt.q_off if fmt.q_off >= 0 else fmt.bpo) // 4

    def _pack(self, objs: ObjectSet, fmt: RecordFormat, n: int) -> tuple[np.ndarray | None, bool]:
        cols = [objs.pos] + ([objs.vel] if fmt.vel_off >= 0 else []) + ([objs.size] if fmt.size_off >= 0 else [])
        with np.errstate(invalid="ignore", over="ignore"):  # overflow to inf fails the bounds check below
            a32 = np.concatenate(cols, axis=1, dtype="<f4") if len(cols) > 1 else objs.pos.astype("<f4")
        plan = fmt.plan
        # float32 values against bounds exact in float32: |pos| <= 1e4, |vel| <= 1e3, size in [0, 100]; NaN fails.
        ok = bool(((a32 >= plan.lo) & (a32 <= plan.hi)).all())  # type: ignore[union-attr]
        if fmt.q_off < 0 or not ok:
            return a32, ok  # the records are exactly the float32 values
        rec = np.zeros(n, plan.dtype)  # type: ignore[union-attr]
        rec["vals"] = a32
        return rec, ok

    def _unpack(
        self, buf: bytes, base: int, fmt: RecordFormat, n: int
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray, np.ndarray, np.ndarray]:
        plan = fmt.plan
        rec = np.frombuffer(buf, plan.dtype, n, base)  # type: ignore[union-attr]
        with np.errstate(all="ignore"):  # NaN payloads (even signalling ones) are reported, not warned
            vals = rec["vals"].astype(np.float64)
            # NaN fails every comparison: one bounds check covers finiteness and every range.
            if not ((vals >= plan.lo) & (vals <= plan.hi)).all():  # type: ignore[union-attr]
                self._raise_bad(vals, fmt)
        vel = vals[:, 3:5] if fmt.vel_off >= 0 else None
        size = vals[:, fmt.size_off // 4 : fmt.size_off // 4 + 3] if fmt.size_off >= 0 else None
        return vals[:, :3], vel, size, np.zeros(n), np.ones(n), np.zeros(n, np.int16)

    @staticmethod
    def _raise_bad(vals: np.ndarray, fmt: RecordFormat) -> None:
        """Raise the error for values that failed the bounds check, naming the first bad group."""
        reason = "non_finite" if not np.isfinite(vals).all() else "out_of_range"
        mag = np.abs(vals)
        if not mag[:, :3].max() <= PAPER_POS_LIMIT:
            raise MessageError(reason, "bad position")
        if fmt.vel_off >= 0 and not mag[:, 3:5].max() <= PAPER_VEL_LIMIT:
            raise MessageError(reason, "bad velocity")
        raise MessageError(reason, "bad size")

    def _bounds_ok(self, name: str, lo: float, hi: float) -> bool:
        if not (math.isfinite(lo) and math.isfinite(hi)) or max(-lo, hi) > 1e30:  # (no float32 overflow below)
            return False
        flo, fhi = float(np.float32(lo)), float(np.float32(hi))  # the cast _values_ok makes (monotone)
        if name == "pos":
            return max(-flo, fhi) <= PAPER_POS_LIMIT
        if name == "vel":
            return max(-flo, fhi) <= PAPER_VEL_LIMIT
        if name == "size":
            return flo >= 0.0 and fhi <= PAPER_SIZE_LIMIT
        return math.isfinite(flo) and math.isfinite(fhi)

    def _values_ok(self, name: str, a: np.ndarray) -> np.ndarray:
        f = a.astype(np.float32)
        ok = np.isfinite(f).all(axis=1)
        if name == "pos":
            ok &= (np.abs(f) <= PAPER_POS_LIMIT).all(axis=1)
        elif name == "vel":
            ok &= (np.abs(f) <= PAPER_VEL_LIMIT).all(axis=1)
        elif name == "size":
            ok &= ((f >= 0) & (f <= PAPER_SIZE_LIMIT)).all(axis=1)
        return ok


class CompactLayout(RecordLayout):
    """Quantized records at ETSI CPM resolutions: int16 position [+ velocity], confidence/class word,
    [+ uint8 size and uint16 yaw] [+ float16/float32 queries]."""

    name = "compact"
    code = 1
    query_dtypes = ("<f2", "<f4")
    _ranges = MappingProxyType(
        {
            "pos": "|x|,|y|,|z| <= 327.67 m relative to the sender",
            "vel": "|vx|,|vy| <= 327.67 m/s",
            "size": "0 <= l,w,h <= 25.5 m",
            "score": "0 <= score <= 1",
            "cls": f"0 <= cls < {_N_CLASSES} (ObjectClass)",
        }
    )

    def wire_query_dtype(self, query_dtype: str) -> str:
        return QUERY_DTYPES[query_dtype]

    def _value_format(self, vel: bool, size: bool) -> tuple[int, int, int, int, int]:
        off = 6
        vel_off = off if vel else -1
        off += 4 if vel else 0
        meta_off = off
        off += 2
        size_off = off if size else -1
        yaw_off = off + 3 if size else -1
        off += 5 if size else 0
        return off, vel_off, meta_off, size_off, yaw_off

    def _plan_fields(self, fmt: RecordFormat) -> tuple[list[str], list[object], list[int]]:
        m = 5 if fmt.vel_off >= 0 else 3
        names = ["iv", "meta", "im"]
        formats: list[object] = [(_I16, (m,)), _U16, (_I16, (m + 1,))]  # "im" overlaps "iv" and "meta"
        offsets = [0, fmt.meta_off, 0]
        if fmt.size_off >= 0:
            names += ["size", "yaw"]
            formats += [(_U8, (3,)), _U16]
            offsets += [fmt.size_off, fmt.yaw_off]
        return names, formats, offsets

    def _plan_bounds(self, fmt: RecordFormat) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
        # Packed columns: position [+ velocity], confidence, [size l, w, h,] class * 128 [, yaw in degrees]; all
        # but the yaw are rounded before the bounds check (the yaw's is |ydeg| < 1e15, before rounding).
        m = 5 if fmt.vel_off >= 0 else 3
        size = fmt.size_off >= 0
        scale = [1.0 / POS_STEP] * m + [1.0 / SCORE_STEP] + ([1.0 / SIZE_STEP] * 3 if size else []) + [128.0]
        lo = [-float(_I16_MAX)] * m + [0.0] + ([0.0] * 3 if size else []) + [0.0]
        hi = [float(_I16_MAX)] * m + [100.0] + ([255.0] * 3 if size else []) + [float((_N_CLASSES - 1) << 7)]
        if size:
            scale.append(1800.0 / math.pi)
            lo.append(-_YAW_DEG_MAX)
            hi.append(_YAW_DEG_MAX)
        return _frozen(scale), _frozen(lo), _frozen(hi)

    def encode_records(self, objs: ObjectSet, fields: Fields, fmt: RecordFormat) -> bytes:
        kernels = _kernels()
        if kernels is not None and fmt.q_off < 0:
            # The compiled path without queries, in one frame: every record byte is written when the kernel
            # succeeds; on a failure, the general path below packs again and names the offending value.
            plan = fmt.plan
            out = _empty(objs.pos.shape[0] * fmt.bpo, _U8)
            if kernels.pack_compact(
                objs.pos, objs.vel, objs.size, objs.yaw, objs.score, objs.cls,
                plan.bounds, fmt.bpo, out,
            ):  # fmt: skip
                return out.tobytes()
        return super().encode_records(objs, fields, fmt)

    def _pack(self, objs: ObjectSet, fmt: RecordFormat, n: int) -> tuple[np.ndarray | None, bool]:
        kernels = _kernels()
        if kernels is None:
            return self._pack_numpy(objs, fmt, n)
        plan = fmt.plan
        out = np.zeros(n * fmt.bpo, dtype=np.uint8)
        ok = kernels.pack_compact(
            objs.pos, objs.vel, objs.size, objs.yaw, objs.score, objs.cls,
            plan.bounds, fmt.bpo, out,
        )  # fmt: skip
        return (out.view(plan.dtype) if fmt.q_off >= 0 else out), ok  # type: ignore[union-attr]

    def _pack_numpy(self, objs: ObjectSet, fmt: RecordFormat, n: int) -> tuple[np.ndarray | None, bool]:
        """:meth:`_pack` in numpy (no numba; the kernels' reference)."""
        plan = fmt.plan
        m = 5 if fmt.vel_off >= 0 else 3
        size = fmt.size_off >= 0
        cols = [objs.pos, objs.vel] if m == 5 else [objs.pos]
        cols.append(objs.score[:, None])
        if size:
            cols.append(objs.size)
        cols.append(objs.cls[:, None])
        if size:
            cols.append(objs.yaw[:, None])
        # One float64 matrix of every packed value, scaled by the same factors as field by field, rounded
        # half-even; then one bounds check (NaN fails it) instead of one min/max per field.
        w = np.concatenate(cols, axis=1, dtype=np.float64)
        with np.errstate(invalid="ignore", over="ignore"):  # overflow to inf fails the bounds check below
            np.multiply(w, plan.scale, out=w)  # type: ignore[union-attr]
            r = w[:, :-1] if size else w
            np.rint(r, out=r)
            if not ((w >= plan.lo) & (w <= plan.hi)).all():  # type: ignore[union-attr]
                return None, False
        cls_col = m + 4 if size else m + 1
        w[:, m] += w[:, cls_col]  # meta word = confidence | class << 7 (exact small integers)
        rec = np.zeros(n, plan.dtype)  # type: ignore[union-attr]
        rec["im"] = w[:, : m + 1]  # int16 codes and the meta word (< 2**15: the same bytes as uint16)
        if size:
            rec["size"] = w[:, m + 1 : m + 4]
            # |code| < 1e15 < 2**53: the float remainder is the exact integer one, in [0, 3600).
            rec["yaw"] = np.mod(np.rint(w[:, -1]), float(_YAW_CODES))
        return rec, True

    def decode_records(self, buf: bytes, base: int, fmt: RecordFormat, n: int, sender: int) -> ObjectSet:
        kernels = _kernels()
        if kernels is None or n == 0:
            return super().decode_records(buf, base, fmt, n, sender)
        # The compiled path, in one frame: the arrays of _unpack and the base class (the kernel fills gt_id,
        # source and age too), the queries after the kernel's checks as there. Yaw, score and age are the rows
        # of one float block, class and source of one int16 block: contiguous 1-D arrays like separate ones
        # (same strides), for fewer allocations and kernel arguments on this once-per-packet path.
        has_vel = fmt.vel_off >= 0
        scaled = _empty((n, 5)) if has_vel else _empty((n, 3))
        size = _empty((n, 3)) if fmt.size_off >= 0 else _NO_SIZE
        vals = _empty((3, n))
        ints = _empty((2, n), _I16)
        gt_id = _empty(n, _I64)
        bad = kernels.unpack_compact(
            buf if type(buf) is bytes else np.frombuffer(buf, dtype=np.uint8), base, fmt.bpo, POS_STEP, SIZE_STEP,
            SCORE_STEP, _YAW_UNIT, _MAX_META, _YAW_CODES, sender, scaled, size, vals, ints, gt_id,
        )  # fmt: skip
        if bad:
            _raise_bad_codes(bad, kernels)
        yaw, score, age = vals[0], vals[1], vals[2]  # (indexing: cheaper than unpacking the array)
        cls, source = ints[0], ints[1]
        # ObjectSet.from_canonical's instance state (every field, in declaration order), stored one by one into
        # the instance dict (cheaper than building a dict and updating it, or than the frozen setattr).
        obj = _new_object(ObjectSet)
        d = obj.__dict__
        d["pos"] = scaled[_POS_COLS]
        d["vel"] = scaled[_VEL_COLS] if has_vel else np.zeros((n, 2))
        d["size"] = size if size is not _NO_SIZE else np.zeros((n, 3))
        d["yaw"] = yaw
        d["score"] = score
        d["cls"] = cls
        d["query"] = None if fmt.q_off < 0 else _decode_queries(buf, base, fmt, n)
        d["gt_id"] = gt_id
        d["source"] = source
        d["age"] = age
        return obj

    def _unpack(
        self, buf: bytes, base: int, fmt: RecordFormat, n: int
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray, np.ndarray, np.ndarray]:
        """The numpy path (without numba; the kernel's reference): with numba, :meth:`decode_records` decodes."""
        return self._unpack_numpy(buf, base, fmt, n)

    def _unpack_numpy(
        self, buf: bytes, base: int, fmt: RecordFormat, n: int
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`_unpack` in numpy (no numba; the kernels' reference)."""
        rec = np.frombuffer(buf, fmt.plan.dtype, n, base)  # type: ignore[union-attr]
        ints = rec["iv"]
        if ints.min() == -32768:
            raise MessageError("out_of_range", "position/velocity code -32768 is reserved")
        scaled = ints * POS_STEP  # VEL_STEP == POS_STEP
        meta = rec["meta"]
        score = _SCORE_OF_META.take(meta)
        if not score.max() <= 1.0:  # +inf: confidence > 100, class code >= 7 or reserved bits set
            raise MessageError("out_of_range", "confidence > 100, unknown class code, or reserved bits set")
        size = None
        yaw = np.zeros(n)
        if fmt.size_off >= 0:
            size = rec["size"] * SIZE_STEP
            ycode = rec["yaw"]
            if ycode.max() >= _YAW_CODES:
                raise MessageError("out_of_range", "yaw code >= 3600")
            yaw = _YAW_OF_CODE.take(ycode)
        vel = scaled[:, 3:] if fmt.vel_off >= 0 else None
        return scaled[:, :3], vel, size, yaw, score, _CLS_OF_META.take(meta)

    def encodable(self, objects: ObjectSet, fields: Fields, q_dtype: str) -> np.ndarray:
        kernels = _kernels()
        if kernels is None or (fields & Fields.QUERY and objects.query is not None):
            return super().encodable(objects, fields, q_dtype)
        # The per-row masks of the numpy path in one compiled pass (a sharing policy asks once per frame).
        out = _empty(objects.pos.shape[0], np.bool_)
        kernels.encodable_compact(
            objects.pos, objects.vel, objects.size, objects.yaw, objects.score, objects.cls,
            bool(fields & Fields.VEL), bool(fields & Fields.SIZE), POS_STEP, SIZE_STEP, SCORE_STEP,
            float(_I16_MAX), _N_CLASSES, out,
        )  # fmt: skip
        return out

    def _extra_arrays(self, objects: ObjectSet, fields: Fields) -> list[tuple[str, np.ndarray]]:
        out = [("yaw", objects.yaw[:, None])] if fields & Fields.SIZE else []
        return [*out, ("score", objects.score[:, None]), ("cls", objects.cls[:, None].astype(np.float64))]

    def _bounds_ok(self, name: str, lo: float, hi: float) -> bool:
        # NaN, infinities, and huge finite values whose code overflows to inf (round() would raise): not sure.
        if not (lo >= -1e300 and hi <= 1e300):
            return False
        # round() is round-half-even like np.rint; x / step is the same IEEE division as in _values_ok.
        if name == "pos" or name == "vel":
            return max(-round(lo / POS_STEP), round(hi / POS_STEP)) <= _I16_MAX
        if name == "size":
            return round(lo / SIZE_STEP) >= 0 and round(hi / SIZE_STEP) <= 255
        if name == "score":
            return round(lo / SCORE_STEP) >= 0 and round(hi / SCORE_STEP) <= 100
        if name == "cls":
            return lo >= 0 and hi < _N_CLASSES
        return True  # yaw: finite is all it needs

    def _values_ok(self, name: str, a: np.ndarray) -> np.ndarray:
        if name == "pos" or name == "vel":
            return (np.abs(np.rint(a / POS_STEP)) <= _I16_MAX).all(axis=1)
        if name == "size":
            c = np.rint(a / SIZE_STEP)
            return ((c >= 0) & (c <= 255)).all(axis=1)
        if name == "score":
            c = np.rint(a / SCORE_STEP)
            return ((c >= 0) & (c <= 100)).all(axis=1)
        if name == "cls":
            return ((a >= 0) & (a < _N_CLASSES)).all(axis=1)
        return np.ones(a.shape[0], dtype=bool)


#: The record layouts, by ``CodecConfig.layout`` name: the one table of layout names.
LAYOUTS: Mapping[str, RecordLayout] = MappingProxyType({lay.name: lay for lay in (PaperLayout(), CompactLayout())})
#: The same layouts by header layout code.
LAYOUT_BY_CODE: Mapping[int, RecordLayout] = MappingProxyType({lay.code: lay for lay in LAYOUTS.values()})
if len(LAYOUT_BY_CODE) != len(LAYOUTS) or not all(0 <= c <= 0x0F for c in LAYOUT_BY_CODE):
    raise RuntimeError("layout codes must be distinct and fit the header's 4-bit layout field")
