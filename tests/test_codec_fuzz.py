"""Fuzzing the decoder: >= 100,000 random and mutated packets; only MessageError, never a bad value.

Mutations: bit flips, truncations, extensions, random bytes (with and without a valid
magic/version prefix), and semantic patches (record or header fields set to NaN/inf/huge/
reserved values) with the CRC and the auth tag RECOMPUTED, so that the value checks behind
the CRC are exercised too. Every packet that decodes must hold finite values within the
layout's documented ranges.
"""

from __future__ import annotations

import contextlib
import math
import zlib
from collections import Counter

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from refpts_env.comm.auth import compute_tag
from refpts_env.comm.codec import HEADER_BYTES, Codec, CodecConfig, MessageError
from refpts_env.comm.keys import insecure_key_from_seed
from refpts_env.comm.layouts import PAPER_POS_LIMIT, PAPER_SIZE_LIMIT, PAPER_VEL_LIMIT
from refpts_env.comm.message import LEVELS, Fields, RefPtsMessage
from refpts_env.types import ObjectSet, Pose

N_PACKETS = 100_000
SPECIAL_F32 = np.array([np.nan, np.inf, -np.inf, 3.4e38, -1e30, 1e5, -0.5, 0.0, 1.0], np.float32)
SPECIAL_U16 = np.array([0, 1, 100, 101, 127, 895, 896, 3599, 3600, 32767, 32768, 65535], np.uint16)
SPECIAL_F16 = np.array([np.nan, np.inf, -np.inf, 65504, 0.0], np.float16)
KEYS = {i: insecure_key_from_seed(3, f"fuzz-{i}") for i in range(4)}


def _objects(rng: np.random.Generator, n: int, qdim: int = 0) -> ObjectSet:
    return ObjectSet(
        pos=rng.uniform(-327, 327, (n, 3)),
        vel=rng.uniform(-300, 300, (n, 2)),
        size=rng.uniform(0, 25.4, (n, 3)),
        yaw=rng.uniform(-10, 10, n),
        score=rng.uniform(0, 1, n),
        cls=rng.integers(0, 7, n),
        query=rng.normal(0, 100, (n, qdim)).astype(np.float32) if qdim else None,
    )


def _corpus(rng: np.random.Generator) -> list[tuple[Codec, bytes, int]]:
    """Valid packets from many configurations: (decoder, packet, tag_bytes)."""
    out = []
    configs = [
        CodecConfig(layout="paper"),
        CodecConfig(layout="compact"),
        CodecConfig(layout="compact", query_dtype="float32", max_payload_bytes=600),
        CodecConfig(layout="compact", auth=True, tag_bytes=8),
        CodecConfig(layout="paper", auth=True, tag_bytes=4, max_payload_bytes=400),
    ]
    for cfg in configs:
        codec = Codec(cfg, KEYS if cfg.auth else None)
        for fields in [*LEVELS.values(), Fields.QUERY, Fields.VEL | Fields.SIZE | Fields.QUERY]:
            qdim = 5 if fields & Fields.QUERY else 0
            for n in (0, 1, 3, 40):
                msg = RefPtsMessage(int(rng.integers(0, 4)), int(rng.integers(0, 2**32)), 1.5, Pose(3.0, -4.0, 1.0),
                                    fields, _objects(rng, n, qdim))  # fmt: skip
                out += [(codec, p, cfg.tag_bytes if cfg.auth else 0) for p in codec.encode(msg)]
    return out


def _reseal(b: bytearray, tag: int) -> bytes:
    """Recompute CRC and (for auth packets) the tag with the sender's real key."""
    end = len(b) - tag - 4
    if end < HEADER_BYTES:
        return bytes(b)
    b[end : end + 4] = zlib.crc32(bytes(b[:end])).to_bytes(4, "little")
    if tag:
        sender = int.from_bytes(b[4:6], "little")
        b[end + 4 :] = compute_tag(KEYS.get(sender, b"x"), bytes(b[: end + 4]), tag)
    return bytes(b)


def _semantic_patch(rng: np.random.Generator, pkt: bytes, tag: int) -> bytes:
    b = bytearray(pkt)
    body = len(b) - tag - 4
    kind = rng.integers(0, 4)
    if kind == 0 and body > HEADER_BYTES + 4:  # a float32 somewhere in the records
        off = int(rng.integers(HEADER_BYTES, body - 3))
        b[off : off + 4] = SPECIAL_F32[rng.integers(0, len(SPECIAL_F32))].tobytes()
    elif kind == 1 and body > HEADER_BYTES + 2:  # a 16-bit word in the records (codes, float16 queries)
        off = int(rng.integers(HEADER_BYTES, body - 1))
        word = SPECIAL_F16[rng.integers(0, 5)] if rng.random() < 0.3 else SPECIAL_U16[rng.integers(0, 12)]
        b[off : off + 2] = word.tobytes()
    elif kind == 2:  # a header field (fragment index/count, object count, query dim, flags)
        off = int(rng.choice([3, 10, 12, 14, 16]))
        if off == 3:
            b[3] = int(rng.integers(0, 256))
        else:
            b[off : off + 2] = SPECIAL_U16[rng.integers(0, 12)].tobytes()
    else:  # random bytes over a random span of the body
        lo = int(rng.integers(2, max(3, body)))
        hi = min(body, lo + int(rng.integers(1, 9)))
        b[lo:hi] = rng.integers(0, 256, hi - lo, dtype=np.uint8).tobytes()
    return _reseal(b, tag)


def _check_values(codec: Codec, pkt: bytes) -> None:
    """A packet that decoded must hold only finite values in the documented ranges."""
    hdr = codec.check_packet(pkt)
    msg = codec.decode_checked([hdr])
    o = msg.objects
    n = len(o)
    for a in (o.pos, o.vel, o.size, o.yaw, o.score):
        assert a.shape[0] == n and np.isfinite(a).all()
    if o.query is not None:
        assert np.isfinite(o.query).all() and o.query.dtype == np.float32
    assert np.isfinite([msg.timestamp, msg.sender_pose.x, msg.sender_pose.y, msg.sender_pose.yaw]).all()
    assert -math.pi < msg.sender_pose.yaw <= math.pi and msg.timestamp >= 0
    if pkt[2] & 0x0F == 0:  # paper
        assert (np.abs(o.pos) <= PAPER_POS_LIMIT).all() and (np.abs(o.vel) <= PAPER_VEL_LIMIT).all()
        assert ((o.size >= 0) & (o.size <= PAPER_SIZE_LIMIT)).all()
    else:
        assert (np.abs(o.pos) <= 327.67 + 1e-9).all() and (np.abs(o.vel) <= 327.67 + 1e-9).all()
        assert ((o.size >= 0) & (o.size <= 25.5 + 1e-9)).all()
        assert ((o.score >= 0) & (o.score <= 1)).all() and ((o.cls >= 0) & (o.cls <= 6)).all()
        assert ((o.yaw > -math.pi) & (o.yaw <= math.pi)).all()
    trailer = 4 + (codec.cfg.tag_bytes if codec.cfg.auth else 0)
    assert hdr.n_objects == n and len(pkt) == HEADER_BYTES + n * hdr.record.bpo + trailer
    assert hdr.layout.code == pkt[2] & 0x0F
    assert 0 <= hdr.frag_index < hdr.frag_count


def test_fuzz_decode_only_raises_message_error() -> None:
    rng = np.random.default_rng(12345)
    corpus = _corpus(rng)
    assert len(corpus) > 100
    outcomes: Counter[str] = Counter()
    by_kind: dict[str, Counter[str]] = {k: Counter() for k in ("flip1", "flip", "trunc", "ext", "rand", "sem")}
    crashes: list[str] = []
    for i in range(N_PACKETS):
        codec, pkt, tag = corpus[int(rng.integers(0, len(corpus)))]
        r = rng.random()
        if r < 0.12:
            kind, b = "flip1", bytearray(pkt)
            pos = int(rng.integers(0, len(b) * 8))
            b[pos >> 3] ^= 1 << (pos & 7)
            data = bytes(b)
        elif r < 0.24:
            kind, b = "flip", bytearray(pkt)
            for pos in rng.integers(0, len(b) * 8, int(rng.integers(2, 9))):
                b[pos >> 3] ^= 1 << (pos & 7)
            data = bytes(b)
        elif r < 0.36:
            kind, data = "trunc", pkt[: int(rng.integers(0, len(pkt)))]
        elif r < 0.44:
            kind, data = "ext", pkt + rng.integers(0, 256, int(rng.integers(1, 64)), dtype=np.uint8).tobytes()
        elif r < 0.56:
            kind = "rand"
            data = rng.integers(0, 256, int(rng.integers(0, 1500)), dtype=np.uint8).tobytes()
            if rng.random() < 0.5:  # a plausible header start reaches the deeper checks
                data = (pkt[:4] + data[4:]) if len(data) >= 4 else data
                if rng.random() < 0.5:
                    data = _reseal(bytearray(data), tag)
        else:
            kind, data = "sem", _semantic_patch(rng, pkt, tag)
        try:
            _check_values(codec, data)
            outcome = "ok"
        except MessageError as e:
            outcome = e.reason
        except AssertionError as e:
            crashes.append(f"#{i} {kind}: decoded a bad value: {e!r} {data.hex()}")
            continue
        except Exception as e:  # the point of the test: nothing but MessageError
            crashes.append(f"#{i} {kind}: {type(e).__name__}: {e} {data.hex()}")
            continue
        outcomes[outcome] += 1
        by_kind[kind][outcome] += 1
    assert not crashes, crashes[:5]
    assert sum(outcomes.values()) == N_PACKETS
    # CRC32 catches every single-bit error: none may decode.
    assert by_kind["flip1"]["ok"] == 0
    # Semantic patches get past the CRC (it was recomputed) and are caught by the value checks...
    sem = by_kind["sem"]
    assert sem["non_finite"] > 500 and sem["out_of_range"] > 500 and sem["bad_fields"] > 100
    assert sem["checksum"] == 0 and sem["auth_failed"] == 0
    # ...while harmless patches still decode (and were range-checked above).
    assert sem["ok"] > 1000
    for reason in ("truncated", "bad_length", "checksum", "bad_magic", "auth_failed"):
        assert outcomes[reason] > 0, reason


@settings(max_examples=60, deadline=None)
@given(
    data=st.binary(min_size=0, max_size=400),
    prefix=st.sampled_from([b"", b"RP\x11\x00", b"RP\x10\x03", b"RP\x11\x87"]),
)
def test_hypothesis_arbitrary_bytes(data: bytes, prefix: bytes) -> None:
    for codec in (Codec(CodecConfig()), Codec(CodecConfig(auth=True), KEYS)):
        pkt = _reseal(bytearray(prefix + data), 8 if codec.cfg.auth else 0) if len(prefix + data) >= 40 else data
        with contextlib.suppress(MessageError):
            _check_values(codec, pkt)
