"""The codec's fast paths equal their references, bit for bit.

* The numba record kernels (``comm/_kernels.py``) pack the same bytes and flag the same rows as the
  layouts' numpy path (``encodable`` too), and decode the same arrays (dtype, shape, strides, bytes) or
  raise the same error.
* A golden digest of encoded bytes, decoded arrays and rejection reasons over a fixed corpus equals the
  one of the implementation before the fast paths (recorded from it): the wire format is unchanged.
* The CRC residue check accepts exactly the packets whose CRC field is right.
* The replay window's O(slide) pruning keeps exactly the entries the full scan kept.
* ``header_values``' fast path, ``decoded_message`` and the decoder's set construction equal the checked
  path / the dataclass constructors.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import math
import zlib
from collections.abc import Iterator

import numpy as np
import pytest
from conftest import assert_identical
from test_codec_fuzz import _objects

from refpts_env.comm import layouts
from refpts_env.comm.auth import _SEQ_MOD, ReplayWindow
from refpts_env.comm.codec import _CRC_RESIDUE, HEADER_BYTES, Codec, CodecConfig, MessageError
from refpts_env.comm.framing import POSE_YAW_UNIT, _checked_header_values, header_values, wire_pose
from refpts_env.comm.keys import insecure_key_from_seed
from refpts_env.comm.message import Fields, RefPtsMessage, decoded_message
from refpts_env.comm.receiver import Receiver
from refpts_env.types import ObjectSet, Pose

COMPACT = layouts.LAYOUTS["compact"]
EDGES = {
    "pos": [327.67, -327.675, 327.665, 327.68, np.nan, np.inf, 1e308, -0.0],
    "vel": [-327.67, 327.675, np.nan, -np.inf],
    "size": [25.5, 25.55, 25.56, -0.05, -0.06, -0.0, np.nan],
    "yaw": [1e15 * math.pi / 1800, float(np.nextafter(1e15, 0)) * math.pi / 1800, -1e12, np.inf, np.nan, -1e-4],
    "score": [1.0, 1.005, 1.0050000001, -0.005, -0.0050001, np.nan],
    "cls": [-1, 7, 6],
}


def _variants(rng: np.random.Generator, n: int, qdim: int) -> Iterator[ObjectSet]:
    """Random sets, then the same with one edge value planted in one field and row."""
    base = _objects(rng, n, qdim)
    yield base
    for name, values in EDGES.items():
        for v in values:
            arrays = {k: (None if a is None else np.array(a, copy=True)) for k, a in vars(base).items()}
            a = arrays[name]
            row = int(rng.integers(0, n))
            if a.ndim == 2:
                a[row, int(rng.integers(0, a.shape[1]))] = v
            else:
                a[row] = v
            yield ObjectSet(**arrays)


def _outcome(fn: object) -> object:
    try:
        return fn()  # type: ignore[operator]
    except MessageError as e:
        return ("error", e.reason, str(e))


needs_kernels = pytest.mark.skipif(layouts._kernels() is None, reason="numba not installed: only the numpy path runs")


def _numpy_only(fn: object) -> object:
    """``fn()`` with the kernels switched off (the layouts' numpy path)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(layouts, "_kernels", lambda: None)
        return fn()  # type: ignore[operator]


@needs_kernels
@pytest.mark.parametrize("bits", range(8))
def test_kernel_pack_equals_numpy(bits: int) -> None:
    rng = np.random.default_rng(bits)
    for q_dtype in ("<f2", "<f4") if bits & Fields.QUERY else ("",):
        qdim = 3 if q_dtype else 0
        fmt = COMPACT.record_format(bits, qdim, q_dtype)
        for n in (1, 2, 9):
            for objs in _variants(rng, n, qdim):
                fast, ok = COMPACT._pack(objs, fmt, n)
                ref, ok_ref = COMPACT._pack_numpy(objs, fmt, n)
                assert ok == ok_ref
                if ok:
                    assert fast.tobytes() == ref.tobytes()  # type: ignore[union-attr]

                def encode(o: ObjectSet = objs, f: layouts.RecordFormat = fmt) -> bytes:
                    return COMPACT.encode_records(o, Fields(bits), f)

                assert_identical(_outcome(encode), _outcome(lambda e=encode: _numpy_only(e)))


@needs_kernels
@pytest.mark.parametrize("bits", range(8))
def test_kernel_encodable_equals_numpy(bits: int) -> None:
    """The compiled ``encodable`` flags the rows the numpy masks flag (edge values of every field, empty sets)."""
    rng = np.random.default_rng(100 + bits)
    flagged = 0
    for qdim in (0, 3):
        for n in (0, 1, 2, 9):
            sets = [_objects(rng, 0, qdim)] if n == 0 else list(_variants(rng, n, qdim))
            # A strided position block (decoded sets hold views like this one).
            sets.append(ObjectSet.from_canonical({**vars(sets[-1]), "pos": np.hstack([sets[-1].pos] * 2)[:, 1:4]}))
            for objs in sets:
                got = COMPACT.encodable(objs, Fields(bits), "<f2")
                ref = _numpy_only(lambda o=objs: COMPACT.encodable(o, Fields(bits), "<f2"))
                assert got.dtype == bool and got.shape == (n,) and np.array_equal(got, ref)
                flagged += int((~got).sum())
    assert flagged > 20  # the edge values were refused somewhere


@needs_kernels
@pytest.mark.parametrize("bits", range(8))
def test_kernel_unpack_equals_numpy(bits: int) -> None:
    rng = np.random.default_rng(10 + bits)
    qdim = 2 if bits & Fields.QUERY else 0
    fmt = COMPACT.record_format(bits, qdim, "<f2" if qdim else "")
    special = np.array([0, 1, 100, 101, 127, 895, 896, 3599, 3600, 32767, 32768, 65535], np.uint16)
    for n in (1, 3, 12):
        good = COMPACT.encode_records(_objects(rng, n, qdim), Fields(bits), fmt)
        for trial in range(300):
            rec = bytearray(good)
            if trial:  # a word of the records set to a code at a boundary (values, meta, yaw, reserved)
                off = int(rng.integers(0, len(rec) - 1))
                rec[off : off + 2] = special[rng.integers(0, len(special))].tobytes()
            buf = bytes(HEADER_BYTES) + bytes(rec) + bytes(4)

            def decode(b: bytes = buf, k: int = n) -> dict:
                return vars(COMPACT.decode_records(b, HEADER_BYTES, fmt, k, 5))

            fast, ref = _outcome(decode), _outcome(lambda d=decode: _numpy_only(d))
            assert_identical(fast, ref)
            if isinstance(fast, dict):
                assert {k: None if v is None else v.strides for k, v in fast.items()} == {
                    k: None if v is None else v.strides
                    for k, v in ref.items()  # type: ignore[union-attr]
                }


@needs_kernels
@pytest.mark.parametrize("field", ["meta", "yaw"])
def test_kernel_decodes_every_code_as_the_numpy_tables(field: str) -> None:
    """Every 16-bit meta word and yaw code: the kernel's products (confidence * step, wrapped code * unit)
    and class equal the numpy path's lookup tables bit for bit, and it flags exactly the invalid codes."""
    fmt = COMPACT.record_format(int(Fields.SIZE), 0, "")  # x y z | meta | l w h | yaw
    codes = np.arange(1 << 16, dtype=np.uint16)
    rec = np.zeros(codes.size, fmt.plan.dtype)  # type: ignore[union-attr]
    rec["meta" if field == "meta" else "yaw"] = codes
    # All records in one buffer: one kernel call writes every row (it flags, and does not stop at, bad ones).
    buf = bytes(HEADER_BYTES) + rec.tobytes()
    n = codes.size
    out = {"scaled": np.empty((n, 3)), "size": np.empty((n, 3)), "vals": np.empty((3, n))}
    out.update(ints=np.empty((2, n), np.int16), gt_id=np.empty(n, np.int64))
    kernels = layouts._kernels()

    def run(b: bytes, k: int, o: dict) -> int:
        return kernels.unpack_compact(  # type: ignore[union-attr]
            b, HEADER_BYTES, fmt.bpo, layouts.POS_STEP, layouts.SIZE_STEP, layouts.SCORE_STEP, layouts._YAW_UNIT,
            layouts._MAX_META, layouts._YAW_CODES, 7, o["scaled"][:k], o["size"][:k], o["vals"][:, :k],
            o["ints"][:, :k], o["gt_id"][:k],
        )  # fmt: skip

    run(buf, n, out)
    yaw, score, age = out["vals"]
    cls, source = out["ints"]
    assert (out["gt_id"] == -1).all() and (source == 7).all() and (age == 0.0).all()
    if field == "meta":
        valid = np.isfinite(layouts._SCORE_OF_META)
        assert valid.sum() == 101 * layouts._N_CLASSES
        assert score[valid].tobytes() == layouts._SCORE_OF_META[valid].tobytes()
        assert cls.tobytes() == layouts._CLS_OF_META.tobytes()
    else:
        valid = codes < layouts._YAW_CODES
        assert yaw[valid].tobytes() == layouts._YAW_OF_CODE.tobytes()
    # Each code alone: flagged exactly when invalid.
    bit = 2 if field == "meta" else 4
    # (vals and ints: one column per record; the rest: one row)
    one = {k: np.empty((len(v), 1) if k in ("vals", "ints") else (1, *v.shape[1:]), v.dtype) for k, v in out.items()}
    for code in range(1 << 16):
        single = bytes(HEADER_BYTES) + rec[code : code + 1].tobytes()
        assert bool(run(single, 1, one) & bit) == (not valid[code]), code
    zero = bytes(HEADER_BYTES) + np.zeros(1, fmt.plan.dtype).tobytes()  # type: ignore[union-attr]
    assert run(zero, 1, one) == 0


# ----------------------------------------------------------------- golden digest of the wire format

#: :func:`corpus_digest` of the implementation before the fast paths (commit 190b7bc), with and without numba.
GOLDEN_DIGEST = "b3b6afbc7b538ef027f2af78d64afb33c0d136f63687923bd71a7446cabf558f"


def corpus_digest() -> str:
    """SHA-256 over encoded bytes, decoded arrays (dtype, shape, strides, bytes) and rejection reasons."""
    h = hashlib.sha256()

    def feed(x: object) -> None:
        if isinstance(x, np.ndarray):
            h.update(f"{x.dtype.str}{x.shape}{x.strides}".encode() + x.tobytes())
        elif isinstance(x, dict):
            for k, v in x.items():
                feed(k)
                feed(v)
        elif isinstance(x, (list, tuple)):
            for v in x:
                feed(v)
        else:
            h.update(repr(x).encode())

    rng = np.random.default_rng(2024)
    key = insecure_key_from_seed(1, "golden")
    configs = [
        CodecConfig(layout="paper"),
        CodecConfig(layout="compact"),
        CodecConfig(layout="compact", query_dtype="float32", max_payload_bytes=300),
        CodecConfig(layout="compact", auth=True, max_payload_bytes=200),
    ]
    for cfg in configs:
        codec = Codec(cfg, key if cfg.auth else None)
        for bits in range(8):
            qdim = 3 if bits & Fields.QUERY else 0
            for n in (0, 1, 20, 45):
                lim = 327.0 if cfg.layout == "compact" else 5e3
                objs = _objects(rng, n, qdim).updated(pos=rng.uniform(-lim, lim, (n, 3)))
                pose = Pose(float(rng.uniform(-1e3, 1e3)), float(rng.uniform(-1e3, 1e3)), float(rng.uniform(-7, 7)))
                msg = RefPtsMessage(
                    int(rng.integers(0, 5)), int(rng.integers(0, 2**32)), 3.25, pose, Fields(bits), objs
                )
                packets = codec.encode(msg, now=3.25)
                feed(packets)
                rx = Receiver(codec, own_id=7)
                for m in rx.accept_many(packets):
                    feed([m.sender_id, m.seq, m.timestamp, m.sender_pose, int(m.fields), vars(m.objects)])
                for p in packets:  # mutated copies: record words at boundary codes, CRC fixed
                    for _ in range(6):
                        b = bytearray(p)
                        end = len(b) - (cfg.tag_bytes if cfg.auth else 0) - 4
                        if end > HEADER_BYTES + 1:
                            off = int(rng.integers(HEADER_BYTES, end - 1))
                            b[off : off + 2] = int(rng.choice([0, 100, 101, 896, 3600, 32768, 65535])).to_bytes(
                                2, "little"
                            )
                        b[end : end + 4] = zlib.crc32(bytes(b[:end])).to_bytes(4, "little")
                        feed(_outcome(lambda q=bytes(b), c=codec: vars(c.decode_checked([c.check_packet(q)]).objects)))
                feed(rx.counts)
    return h.hexdigest()


def test_wire_format_and_decoding_equal_the_recorded_implementation() -> None:
    assert corpus_digest() == GOLDEN_DIGEST
    assert _numpy_only(corpus_digest) == GOLDEN_DIGEST


# ----------------------------------------------------------------- CRC residue, replay window, constructors


def test_crc_residue_accepts_exactly_the_right_crc() -> None:
    rng = np.random.default_rng(3)
    for size in (0, 1, 7, 36, 300):
        body = rng.integers(0, 256, size, dtype=np.uint8).tobytes()
        right = zlib.crc32(body).to_bytes(4, "little")
        assert zlib.crc32(body + right) == _CRC_RESIDUE
        for _ in range(500):
            field = rng.integers(0, 256, 4, dtype=np.uint8).tobytes()
            assert (zlib.crc32(body + field) == _CRC_RESIDUE) == (field == right)
        for bit in range(32):  # every single-bit error of the CRC field
            wrong = (int.from_bytes(right, "little") ^ (1 << bit)).to_bytes(4, "little")
            assert zlib.crc32(body + wrong) != _CRC_RESIDUE


class _ScanWindow(ReplayWindow):
    """The replay window as it was: a forward slide scans the whole window for entries that fell out."""

    def check_and_update(self, sender: int, seq: int, frag: int, t_ms: int | None = None) -> bool:
        top = self._top.get(sender)
        if top is not None and 0 < (seq - top) % _SEQ_MOD < _SEQ_MOD // 2:
            seen = self._seen[sender]
            floor = self._floor_t.get(sender)
            if floor is None or t_ms is None or t_ms > floor:
                self._top[sender] = seq
                for s in [s for s in seen if (seq - s) % _SEQ_MOD >= self.size]:
                    del seen[s]
                seen[seq] = 1 << frag
                self._note_time(sender, t_ms)
                return True
        return super().check_and_update(sender, seq, frag, t_ms)


@pytest.mark.parametrize("size", [1, 5, 64])
def test_replay_window_pruning_equals_the_full_scan(size: int) -> None:
    rng = np.random.default_rng(size)
    fast, ref = ReplayWindow(size, 3), _ScanWindow(size, 3)
    seq = {s: int(rng.integers(0, 2**32)) for s in range(4)}
    t = 0
    for _ in range(20000):
        sender = int(rng.integers(0, 4))
        step = int(rng.choice([0, 1, 1, 2, -1, -3, size - 1, size, size + 1, -size, 2**31 - 1, 2**31, 2**32 - 2]))
        seq[sender] = (seq[sender] + step) % _SEQ_MOD
        t += int(rng.integers(-50, 200))
        args = (sender, seq[sender], int(rng.integers(0, 4)), None if rng.random() < 0.1 else max(t, 0))
        assert fast.check_and_update(*args) == ref.check_and_update(*args)
        assert fast._seen == ref._seen and fast._top == ref._top
        assert fast._newest_t == ref._newest_t and fast._floor_t == ref._floor_t


def test_header_values_fast_path_equals_the_checked_path() -> None:
    rng = np.random.default_rng(5)
    objs = ObjectSet.empty()
    for _ in range(3000):
        pose = Pose(*(float(v) for v in rng.uniform(-3e7, 3e7, 2) * rng.random()), float(rng.uniform(-20, 20)))
        t = float(rng.choice([0.0, 4294967.295, 4294967.2955, float(rng.uniform(0, 1e6))]))
        msg = RefPtsMessage(int(rng.integers(0, 32768)), int(rng.integers(0, 2**34)), t, pose, Fields.VEL, objs)
        assert _outcome(lambda m=msg: header_values(m)) == _outcome(lambda m=msg: _checked_header_values(m))
    # Non-finite values, and finite ones whose sum overflows (the fast path's finiteness test is on the sum;
    # |x|, |y| stay below 1.8e306, where x * 100 would overflow to inf in both paths' round()).
    special = [0.0, 1.5, -2.5e6, 1e306, -1e306, np.inf, -np.inf, np.nan]
    yaws = [*special, 1.79e308, -1.79e308]
    for t, x, y, yaw in (
        (t, x, y, yaw) for t in (0.0, 7.5, np.inf, np.nan) for x in special for y in special for yaw in yaws
    ):
        msg = RefPtsMessage(3, 9, t, Pose(x, y, yaw), Fields.VEL, objs)
        assert _outcome(lambda m=msg: header_values(m)) == _outcome(lambda m=msg: _checked_header_values(m))


def test_decoder_constructors_equal_the_dataclass_ones() -> None:
    objs = _objects(np.random.default_rng(6), 4)
    pose = Pose(1.0, 2.0, 0.5)
    # RefPtsMessage's own __init__ against the one dataclass would generate for the same fields.
    generated = dataclasses.make_dataclass(
        "RefPtsMessage", [(f.name, f.type) for f in dataclasses.fields(RefPtsMessage)], frozen=True, eq=False
    )
    args = (3, 9, 1.5, pose, Fields.SIZE, objs)
    for fast, ref in (
        (RefPtsMessage(*args), generated(*args)),
        (RefPtsMessage(**dict(zip(generated.__match_args__, args, strict=True))), generated(*args)),
        (decoded_message(*args), generated(*args)),
    ):
        assert type(fast) is RefPtsMessage and list(vars(fast).items()) == list(vars(ref).items())
    with pytest.raises(dataclasses.FrozenInstanceError):
        RefPtsMessage(*args).seq = 1  # type: ignore[misc]
    assert vars(dataclasses.replace(RefPtsMessage(*args), seq=4)) == {**vars(generated(*args)), "seq": 4}
    with pytest.raises(TypeError):
        RefPtsMessage(*args[:5])  # type: ignore[call-arg]
    arrays = {k: getattr(objs, k) for k in vars(objs)}
    built, canonical = layouts._canonical_set(arrays), ObjectSet.from_canonical(arrays)
    assert type(built) is ObjectSet and list(vars(built)) == list(vars(canonical))
    assert all(vars(built)[k] is vars(canonical)[k] for k in arrays)
    for x_cm, y_cm, yaw_code in ((0, 0, 0), (-123456, 98765, 32768), (2**31 - 1, -(2**31), 65535), (1, -1, 16384)):
        fast_pose = wire_pose(x_cm, y_cm, yaw_code)
        yaw = yaw_code * POSE_YAW_UNIT
        ref_pose = Pose(x_cm * 0.01, y_cm * 0.01, math.pi - ((math.pi - yaw) % (2.0 * math.pi)))
        assert type(fast_pose) is Pose and list(vars(fast_pose).items()) == list(vars(ref_pose).items())


def test_fields_or_equals_the_enum_one() -> None:
    """``Fields.__or__``'s lookup gives what ``enum.IntFlag.__or__`` gives: the same members, types, errors."""
    ref = enum.IntFlag("Fields", {"NONE": 0, "VEL": 1, "SIZE": 2, "QUERY": 4})

    def result(fn: object) -> object:
        try:
            r = fn()  # type: ignore[operator]
        except TypeError as e:
            return ("TypeError", str(e))
        return type(r).__name__, int(r), repr(r), str(r)

    others = [*range(-1, 12), 2**70, True, 2.0, "x", None]
    for a in range(8):
        fa, ra = Fields(a), ref(a)
        for b in others + [f"member {v}" for v in range(8)]:
            fb, rb = (Fields(int(b[7:])), ref(int(b[7:]))) if isinstance(b, str) and b.startswith("member") else (b, b)
            assert result(lambda x=fa, y=fb: x | y) == result(lambda x=ra, y=rb: x | y), (a, b)
            assert result(lambda x=fa, y=fb: y | x) == result(lambda x=ra, y=rb: y | x), (a, b)
        for b in range(8):
            assert (Fields(a) | Fields(b)) is Fields(a | b) and (Fields(a) | b) is Fields(a | b)
