"""Wire format: exact sizes, packetization, round trips, strict decoding, authentication and replay."""

from __future__ import annotations

import math
import struct
import zlib

import numpy as np
import pytest

from refpts_env.comm.auth import ReplayWindow, compute_tag
from refpts_env.comm.codec import HEADER_BYTES, REASONS, Codec, CodecConfig, MessageError
from refpts_env.comm.keys import insecure_key_from_seed
from refpts_env.comm.layouts import LAYOUT_BY_CODE, LAYOUTS
from refpts_env.comm.message import LEVELS, Fields, RefPtsMessage
from refpts_env.comm.receiver import Receiver, merge_fragments
from refpts_env.config import ConfigError, build
from refpts_env.types import ObjectSet, Pose

ALL_FIELDS = [Fields(v) for v in range(8)]
K16 = b"0123456789abcdef"  # a 16-byte test key (the shortest accepted)
CPM = {"pos": 13.0, "pos_vel": 18.8, "pos_size": 17.9, "pos_vel_size": 23.6}


def objects(rng: np.random.Generator, n: int, qdim: int = 0, lim: float = 300.0) -> ObjectSet:
    return ObjectSet(
        pos=rng.uniform(-lim, lim, (n, 3)),
        vel=rng.uniform(-60, 60, (n, 2)),
        size=rng.uniform(0, 25.5, (n, 3)),
        yaw=rng.uniform(-4 * np.pi, 4 * np.pi, n),
        score=rng.uniform(0, 1, n),
        cls=rng.integers(0, 7, n),
        query=rng.normal(0, 3, (n, qdim)).astype(np.float32) if qdim else None,
        gt_id=np.arange(n),
    )


def message(objs: ObjectSet, fields: Fields, sender: int = 3, seq: int = 41) -> RefPtsMessage:
    return RefPtsMessage(sender, seq, 12.3, Pose(1234.567, -89.012, 2.5), fields, objs)


def decode(codec: Codec, packets: object) -> RefPtsMessage:
    """Decode one packet, or a list of packets of one message, through the codec's two-step path."""
    if isinstance(packets, list):
        return codec.decode_checked([codec.check_packet(p) for p in packets])
    return codec.decode_checked([codec.check_packet(packets)])  # type: ignore[arg-type]


def fix_crc(pkt: bytes | bytearray, tag: int = 0, key: bytes | None = None) -> bytes:
    """Recompute CRC (and tag) of a patched packet so that the semantic checks are reached."""
    b = bytearray(pkt)
    end = len(b) - tag - 4
    b[end : end + 4] = zlib.crc32(bytes(b[:end])).to_bytes(4, "little")
    if key is not None:
        b[end + 4 :] = compute_tag(key, bytes(b[: end + 4]), tag)
    return bytes(b)


# ------------------------------------------------------------------- sizes


@pytest.mark.parametrize(("level", "bpo", "kib"), [("pos", 12, 10.5), ("pos_vel", 20, 17.6), ("pos_size", 24, 21.1)])
def test_paper_layout_matches_table4(level: str, bpo: int, kib: float) -> None:
    codec = Codec(CodecConfig(layout="paper"))
    fields = LEVELS[level]
    assert codec.bytes_per_object(fields) == bpo
    assert round(900 * bpo / 1024, 1) == kib
    packets = codec.encode(message(objects(np.random.default_rng(0), 900), fields))
    k = (1398 - 36) // bpo
    assert len(packets) == math.ceil(900 / k) == codec.packet_count(900, fields)
    assert sum(map(len, packets)) == 900 * bpo + len(packets) * codec.header_bytes()


def test_paper_both_and_queries() -> None:
    codec = Codec(CodecConfig(layout="paper"))
    both = LEVELS["pos_vel_size"]
    assert codec.bytes_per_object(both) == 32
    assert 900 * 32 == 28800 and round(28800 / 1024, 3) == 28.125  # the paper prints 28.1 / 28.2 KB
    assert round(900 * 12 * 5 / 1024, 1) == 52.7  # KiB/s at 5 FPS
    # Queries: D float32 per object (UniV2X: 900 x 256 x 4 B ~ 939 KB with its own overhead).
    assert codec.bytes_per_object(Fields.QUERY, 256) == 12 + 1024
    assert codec.bytes_per_object(both | Fields.QUERY, 256) == 32 + 1024
    assert codec.message_bytes(900, Fields.QUERY, 256) == 900 * 1036 + 900 * 36


def test_header_bytes() -> None:
    assert HEADER_BYTES == 32
    assert Codec(CodecConfig()).header_bytes() == 36 < 37
    for tag in (4, 8, 16, 32):
        assert Codec(CodecConfig(auth=True, tag_bytes=tag), {0: K16}).header_bytes() == 36 + tag


def test_compact_smaller_than_cpm() -> None:
    codec = Codec(CodecConfig())
    sizes = {name: codec.bytes_per_object(f) for name, f in LEVELS.items()}
    assert sizes == {"pos": 8, "pos_vel": 12, "pos_size": 13, "pos_vel_size": 17}
    for name, b in sizes.items():
        assert b < CPM[name]
    assert codec.bytes_per_object(Fields.QUERY, 256) == 8 + 512
    assert Codec(CodecConfig(query_dtype="float32")).bytes_per_object(Fields.QUERY, 256) == 8 + 1024


@pytest.mark.parametrize("layout", ["paper", "compact"])
@pytest.mark.parametrize("auth", [False, True])
def test_message_bytes_equals_encoded_length(layout: str, auth: bool) -> None:
    rng = np.random.default_rng(1)
    cfg = CodecConfig(layout=layout, auth=auth, tag_bytes=12, max_payload_bytes=int(rng.choice([300, 1398])))
    codec = Codec(cfg, {3: b"sixteen byte key"} if auth else None)
    pool = objects(rng, 400, qdim=7)
    for fields in ALL_FIELDS:
        k = codec.objects_per_packet(fields, 7)
        for n in sorted({0, 1, 2, k - 1, k, k + 1, 2 * k, 2 * k + 1, int(rng.integers(0, 400)), 400}):
            packets = codec.encode(message(pool.select(np.arange(n)), fields))
            assert sum(map(len, packets)) == codec.message_bytes(n, fields, 7)
            assert len(packets) == codec.packet_count(n, fields, 7)
            assert all(len(p) <= cfg.max_payload_bytes for p in packets)
            longest = HEADER_BYTES + 4 + (12 if auth else 0) + min(n, k) * codec.bytes_per_object(fields, 7)
            assert max(map(len, packets)) == longest


@pytest.mark.parametrize("overhead", [0, 44])
def test_max_objects_is_the_largest_fitting_count(overhead: int) -> None:
    codec = Codec(CodecConfig(max_payload_bytes=200))
    for fields, qdim in ((Fields.NONE, 0), (LEVELS["pos_vel_size"], 0), (Fields.QUERY, 20)):
        cost = [
            codec.message_bytes(n, fields, qdim) + codec.packet_count(n, fields, qdim) * overhead for n in range(200)
        ]
        for budget in [*range(0, 700, 7), cost[50], cost[50] - 1, cost[51] - 1]:
            expect = max([n for n in range(1, 200) if cost[n] <= budget], default=0)
            assert codec.max_objects(budget, fields, qdim, per_packet_overhead=overhead) == expect, (fields, budget)


def test_size_functions_reject_bad_arguments() -> None:
    codec = Codec(CodecConfig(max_payload_bytes=64))
    with pytest.raises(ValueError, match="query_dim"):
        codec.bytes_per_object(Fields.QUERY, 0)
    with pytest.raises(ValueError, match="n_objects"):
        codec.message_bytes(-1, Fields.NONE)
    with pytest.raises(ValueError, match="does not fit"):
        codec.packet_count(1, Fields.QUERY, 100)
    assert codec.max_objects(10_000, Fields.QUERY, 100) == 0


# -------------------------------------------------------------- round trips


@pytest.mark.parametrize("qdtype", ["float16", "float32"])
def test_compact_round_trip_within_quantization(qdtype: str) -> None:
    rng = np.random.default_rng(2)
    codec = Codec(CodecConfig(query_dtype=qdtype))
    objs = objects(rng, 500, qdim=16)
    edge = objs.with_(pos=np.vstack([[[327.67, -327.67, 327.674]], objs.pos[1:]]))  # the range ends encode
    for fields in (LEVELS["pos_vel_size"] | Fields.QUERY, LEVELS["pos_vel_size"], Fields.NONE):
        msg = message(edge, fields)
        out = merge_fragments([decode(codec, p) for p in codec.encode(msg)])
        o = out.objects
        assert len(o) == 500
        eps = 1e-9
        assert np.abs(o.pos - edge.pos).max() <= 0.005 + eps
        assert np.abs(o.score - edge.score).max() <= 0.005 + eps
        np.testing.assert_array_equal(o.cls, edge.cls)
        np.testing.assert_array_equal(o.source, np.full(500, 3))
        np.testing.assert_array_equal(o.gt_id, np.full(500, -1))  # ground truth never travels
        if fields & Fields.VEL:
            assert np.abs(o.vel - edge.vel).max() <= 0.005 + eps
        else:
            assert not o.vel.any()
        if fields & Fields.SIZE:
            assert np.abs(o.size - edge.size).max() <= 0.05 + eps
            dyaw = np.abs(np.angle(np.exp(1j * (o.yaw - edge.yaw))))
            assert dyaw.max() <= math.radians(0.05) + eps
            assert (o.yaw > -np.pi).all() and (o.yaw <= np.pi).all()
        else:
            assert not o.size.any() and not o.yaw.any()
        if fields & Fields.QUERY:
            if qdtype == "float32":
                np.testing.assert_array_equal(o.query, edge.query)
            else:
                assert np.abs(o.query - edge.query).max() <= np.abs(edge.query).max() * 2.0**-11
        else:
            assert o.query is None
        assert out.sender_id == 3 and out.seq == 41 and out.fields == fields
        assert abs(out.timestamp - 12.3) <= 0.0005
        p = out.sender_pose
        assert abs(p.x - 1234.567) <= 0.005 and abs(p.y + 89.012) <= 0.005
        assert abs(p.yaw - (2.5 - 2 * math.pi * 0)) <= math.pi / 65536 + eps


def test_paper_round_trip_is_float32_exact() -> None:
    objs = objects(np.random.default_rng(3), 300, qdim=8)
    codec = Codec(CodecConfig(layout="paper"))
    fields = LEVELS["pos_vel_size"] | Fields.QUERY
    o = decode(codec, codec.encode(message(objs, fields))).objects
    np.testing.assert_array_equal(o.pos, objs.pos.astype(np.float32))
    np.testing.assert_array_equal(o.vel, objs.vel.astype(np.float32))
    np.testing.assert_array_equal(o.size, objs.size.astype(np.float32))
    np.testing.assert_array_equal(o.query, objs.query)
    # Not carried by the paper layout: documented defaults.
    assert (o.score == 1.0).all() and (o.cls == 0).all() and (o.yaw == 0).all()


def test_packets_decode_independently() -> None:
    codec = Codec(CodecConfig())
    objs = objects(np.random.default_rng(4), 900)
    fields = LEVELS["pos_vel_size"]
    packets = codec.encode(message(objs, fields))
    k = codec.objects_per_packet(fields)
    assert len(packets) == 12 and k == (1398 - 36) // 17
    full = merge_fragments([decode(codec, p) for p in packets]).objects
    for drop in (0, 5, len(packets) - 1):
        rx = Receiver(codec)
        kept = [rx.accept_packet(p) for i, p in enumerate(packets) if i != drop]
        assert all(d is not None for d in kept) and rx.counts["accepted"] == len(packets) - 1
        assert [d.frag_index for d in kept] == [i for i in range(len(packets)) if i != drop]
        assert all(d.frag_count == len(packets) for d in kept)
        got = merge_fragments([d.message for d in kept]).objects
        rows = np.array([r for r in range(900) if not drop * k <= r < (drop + 1) * k])
        np.testing.assert_array_equal(got.pos, full.pos[rows])
        np.testing.assert_array_equal(got.size, full.size[rows])


def test_heartbeat_and_determinism() -> None:
    codec = Codec(CodecConfig())
    msg = message(ObjectSet.empty(), LEVELS["pos_vel"], seq=7)
    (pkt,) = codec.encode(msg)
    assert len(pkt) == codec.header_bytes() == codec.message_bytes(0, Fields.VEL)
    out = decode(codec, pkt)
    assert len(out.objects) == 0 and out.seq == 7 and abs(out.sender_pose.x - 1234.567) < 0.006
    objs = objects(np.random.default_rng(5), 100)
    assert codec.encode(message(objs, Fields.SIZE)) == codec.encode(message(objs, Fields.SIZE))


def test_decode_checked_merges_one_message_and_checks_consistency() -> None:
    codec = Codec(CodecConfig())
    objs = objects(np.random.default_rng(6), 400)
    a = codec.encode(message(objs, Fields.NONE, seq=1))
    b = codec.encode(message(objs, Fields.NONE, seq=2))
    ref = merge_fragments([decode(codec, p) for p in a]).objects
    np.testing.assert_array_equal(decode(codec, a).objects.pos, ref.pos)
    assert len(ref) == 400
    for bad in ([a[0], b[1]], [a[0], a[0]]):
        with pytest.raises(MessageError) as e:
            decode(codec, bad)
        assert e.value.reason == "inconsistent"
    with pytest.raises(MessageError) as e:
        codec.decode_checked([])
    assert e.value.reason == "inconsistent"


def test_layouts_come_from_one_registry_and_any_codec_decodes_any_layout() -> None:
    rng = np.random.default_rng(13)
    assert set(LAYOUTS) == {"paper", "compact"}
    for name, lay in LAYOUTS.items():
        codec = Codec(CodecConfig(layout=name))
        assert codec.layout is lay and lay.name == name and LAYOUT_BY_CODE[lay.code] is lay
        (pkt,) = codec.encode(message(objects(rng, 3, lim=100), LEVELS["pos_vel_size"]))
        assert pkt[2] == (1 << 4) | lay.code  # version 1, this layout's code
        other = Codec(CodecConfig(layout="compact" if name == "paper" else "paper"))
        np.testing.assert_array_equal(decode(other, pkt).objects.size, decode(codec, pkt).objects.size)
    with pytest.raises(ConfigError, match="must be one of 'paper', 'compact'"):
        CodecConfig(layout="json")
    with pytest.raises(ConfigError, match="query_dtype"):
        CodecConfig(query_dtype="bfloat16")


def test_paper_packet_with_float16_queries_is_refused() -> None:
    codec = Codec(CodecConfig(layout="paper"))
    (pkt,) = codec.encode(message(objects(np.random.default_rng(14), 2, qdim=3, lim=100), Fields.QUERY))
    assert pkt[3] & 0x08  # float32-query flag
    with pytest.raises(MessageError, match="paper layout queries must be float32") as e:
        decode(codec, _patched(pkt, 3, "<B", pkt[3] & ~0x08))
    assert e.value.reason == "bad_fields"


@pytest.mark.parametrize("yaw", [math.pi, -math.pi, 1.5 * math.pi, -1e-4, 7.0, -20.0])
def test_sender_pose_yaw_is_wrapped_on_decode(yaw: float) -> None:
    codec = Codec(CodecConfig())
    (pkt,) = codec.encode(RefPtsMessage(0, 0, 0.0, Pose(0.0, 0.0, yaw), Fields.NONE, ObjectSet.empty()))
    got = decode(codec, pkt).sender_pose.yaw
    assert isinstance(got, float) and -math.pi < got <= math.pi
    assert abs(math.remainder(got - yaw, 2 * math.pi)) <= math.pi / 65536 + 1e-12


# ------------------------------------------------------------ encode errors


@pytest.mark.parametrize(
    ("layout", "change", "reason", "words"),
    [
        ("compact", {"pos": (0, 1, np.nan)}, "non_finite", "objects.pos"),
        ("compact", {"vel": (3, 0, np.inf)}, "non_finite", "objects.vel"),
        ("compact", {"pos": (2, 0, 327.68)}, "out_of_range", "row 2"),
        ("compact", {"pos": (2, 2, -400.0)}, "out_of_range", "327.67"),
        ("compact", {"size": (1, 0, 25.6)}, "out_of_range", "objects.size"),
        ("compact", {"size": (1, 2, -0.2)}, "out_of_range", "objects.size"),
        ("compact", {"score": (4, None, 1.01)}, "out_of_range", "objects.score"),
        ("compact", {"cls": (4, None, 7)}, "out_of_range", "objects.cls"),
        ("compact", {"yaw": (4, None, np.inf)}, "non_finite", "objects.yaw"),
        ("compact", {"query": (0, 3, 70000.0)}, "out_of_range", "float16"),
        ("paper", {"pos": (0, 0, 2e4)}, "out_of_range", "objects.pos"),
        ("paper", {"vel": (0, 0, np.nan)}, "non_finite", "objects.vel"),
        ("paper", {"size": (0, 0, -1.0)}, "out_of_range", "objects.size"),
        ("paper", {"query": (0, 0, np.nan)}, "non_finite", "objects.query"),
    ],
)
def test_encode_refuses_bad_values(layout: str, change: dict, reason: str, words: str) -> None:
    objs = objects(np.random.default_rng(7), 10, qdim=4, lim=100)
    ((name, (row, col, val)),) = change.items()
    arr = getattr(objs, name).copy()
    if col is None:
        arr[row] = val
    else:
        arr[row, col] = val
    bad = objs.with_(**{name: arr})
    codec = Codec(CodecConfig(layout=layout))
    fields = LEVELS["pos_vel_size"] | Fields.QUERY
    with pytest.raises(MessageError) as e:
        codec.encode(message(bad, fields))
    assert e.value.reason == reason and words in str(e.value)
    mask = codec.encodable(bad, fields)
    assert not mask[row] and mask.sum() == 9


def test_encode_refuses_bad_header_values() -> None:
    codec = Codec(CodecConfig())
    objs = objects(np.random.default_rng(8), 3, lim=100)
    cases = [
        (RefPtsMessage(40000, 0, 0.0, Pose(0, 0, 0), Fields.NONE, objs), "out_of_range", "sender_id"),
        (RefPtsMessage(1, -1, 0.0, Pose(0, 0, 0), Fields.NONE, objs), "out_of_range", "seq"),
        (RefPtsMessage(1, 0, -0.1, Pose(0, 0, 0), Fields.NONE, objs), "out_of_range", "timestamp"),
        (RefPtsMessage(1, 0, math.nan, Pose(0, 0, 0), Fields.NONE, objs), "non_finite", "timestamp"),
        (RefPtsMessage(1, 0, 0.0, Pose(math.inf, 0, 0), Fields.NONE, objs), "non_finite", "sender_pose.x"),
        (RefPtsMessage(1, 0, 0.0, Pose(0, 3e7, 0), Fields.NONE, objs), "out_of_range", "sender_pose"),
        # Finite values whose wire units overflow to inf (x 100, x 1000): out of range, not an OverflowError.
        (RefPtsMessage(1, 0, 0.0, Pose(1e307, 0, 0), Fields.NONE, objs), "out_of_range", "sender_pose"),
        (RefPtsMessage(1, 0, 0.0, Pose(0, -1e307, 0), Fields.NONE, objs), "out_of_range", "sender_pose"),
        (RefPtsMessage(1, 0, 0.0, Pose(1.7e308, 1.7e308, 0), Fields.NONE, objs), "out_of_range", "sender_pose"),
        (RefPtsMessage(1, 0, 1e306, Pose(0, 0, 0), Fields.NONE, objs), "out_of_range", "timestamp"),
        (RefPtsMessage(1, 0, 0.0, Pose(0, 0, 0), Fields.QUERY, objs), "bad_fields", "query"),
    ]
    for msg, reason, words in cases:
        with pytest.raises(MessageError) as e:
            codec.encode(msg)
        assert e.value.reason == reason and words in str(e.value), str(e.value)
    # seq wraps at 2**32
    assert decode(codec, codec.encode(RefPtsMessage(1, 2**32 + 5, 0.0, Pose(0, 0, 0), Fields.NONE, objs))[0]).seq == 5


# ------------------------------------------------------------ decode errors


def _patched(pkt: bytes, off: int, fmt: str, value: object) -> bytes:
    b = bytearray(pkt)
    struct.pack_into(fmt, b, off, value)
    return fix_crc(b)


def test_decode_rejects_malformed_packets() -> None:
    codec = Codec(CodecConfig(max_payload_bytes=1398))
    objs = objects(np.random.default_rng(9), 60, lim=100)
    size_fields = LEVELS["pos_vel_size"]
    pkt = codec.encode(message(objs, size_fields))[0]
    bpo = 17
    rec0 = HEADER_BYTES
    cases = {
        "truncated": [pkt[:20], pkt[:-1], b""],
        "bad_length": [pkt + b"\0", fix_crc(pkt[:-4] + b"\0" * 5)],
        "bad_magic": [b"XP" + pkt[2:]],
        "bad_version": [_patched(pkt, 2, "<B", (2 << 4) | 1)],
        "bad_layout": [_patched(pkt, 2, "<B", (1 << 4) | 7)],
        "checksum": [pkt[:40] + bytes([pkt[40] ^ 1]) + pkt[41:]],
        "bad_fields": [_patched(pkt, 3, "<B", 0x13), _patched(pkt, 16, "<H", 4)],
        "oversized": [pkt + b"\0" * 1400],
        "out_of_range": [
            _patched(pkt, 10, "<H", 9),  # fragment index >= count
            _patched(pkt, 12, "<H", 0),  # fragment count 0
            _patched(pkt, rec0 + 2, "<h", -32768),  # reserved position code
            _patched(pkt, rec0 + 10, "<H", 101),  # confidence 101
            _patched(pkt, rec0 + bpo + 10, "<H", 7 << 7),  # class 7
            _patched(pkt, rec0 + 10, "<H", 1 << 12),  # reserved bits
            _patched(pkt, rec0 + 15, "<H", 3600),  # yaw code
        ],
        "bad_type": ["not bytes", 12345, None],
    }
    for reason, pkts in cases.items():
        for i, p in enumerate(pkts):
            with pytest.raises(MessageError) as e:
                decode(codec, p)
            assert e.value.reason == reason, (reason, i, str(e.value))
    assert set(cases) <= set(REASONS)
    # bytearray / memoryview inputs are accepted
    assert len(decode(codec, memoryview(bytearray(pkt))).objects) == len(decode(codec, pkt).objects) == 60


def test_decode_rejects_non_finite_values() -> None:
    objs = objects(np.random.default_rng(10), 5, qdim=4, lim=100)
    paper = Codec(CodecConfig(layout="paper"))
    pkt = paper.encode(message(objs, Fields.VEL))[0]
    for off, val, reason in ((0, math.nan, "non_finite"), (4, math.inf, "non_finite"), (16, 2e3, "out_of_range")):
        with pytest.raises(MessageError) as e:
            decode(paper, _patched(pkt, HEADER_BYTES + 20 + off, "<f", val))
        assert e.value.reason == reason
    compact = Codec(CodecConfig())
    pkt = compact.encode(message(objs, Fields.QUERY))[0]
    with pytest.raises(MessageError) as e:
        decode(compact, _patched(pkt, HEADER_BYTES + 8 + 2, "<e", math.nan))
    assert e.value.reason == "non_finite"
    # a query dim that cannot fit one record in a packet is refused before any arithmetic on it
    with pytest.raises(MessageError) as e:
        decode(compact, _patched(pkt, 16, "<H", 60000))
    assert e.value.reason == "out_of_range"


# ------------------------------------------------------------------- auth


def seed_keys(seed: int, ids: range) -> dict[int, bytes]:
    """Per-sender test keys (the documented insecure seed mode)."""
    return {i: insecure_key_from_seed(seed, f"test-{i}") for i in ids}


def test_insecure_seed_keys_deterministic() -> None:
    a, b = seed_keys(7, range(4)), seed_keys(7, range(4))
    assert a == b and len(set(a.values())) == 4 and all(len(k) == 32 for k in a.values())
    assert seed_keys(8, range(4))[0] != a[0]
    with pytest.raises(ValueError, match="seed"):
        insecure_key_from_seed(-1, "x")


def test_auth_rejects_forged_altered_replayed_and_counts() -> None:
    keys = seed_keys(1, range(3))
    cfg = CodecConfig(auth=True, tag_bytes=16, replay_window=8)
    codec = Codec(cfg, keys)
    plain = Codec(CodecConfig(max_payload_bytes=1398 - 16))  # same packetization, no tag
    objs = objects(np.random.default_rng(11), 200, lim=100)
    fields = LEVELS["pos_vel"]
    good = codec.encode(message(objs, fields, sender=1, seq=100))
    untagged = plain.encode(message(objs, fields, sender=1, seq=100))
    assert [len(p) for p in good] == [len(p) + 16 for p in untagged]  # tags are bandwidth
    assert codec.message_bytes(200, fields) == sum(map(len, good))
    forged = Codec(cfg, {1: b"wrong key, 16 bytes"}).encode(message(objs, fields, sender=1, seq=101))
    tag = 16  # altered: CRC recomputed, tag stale
    altered = bytearray(good[0])
    altered[40] ^= 4
    end = len(altered) - tag - 4
    altered[end : end + 4] = zlib.crc32(bytes(altered[:end])).to_bytes(4, "little")
    stranger = Codec(cfg, {2: keys[2], 9: b"k9" * 8}).encode(message(objs, fields, sender=9, seq=0))
    rx = Receiver(codec)
    assert all(rx.accept(p) is not None for p in good)
    assert rx.accept(good[0]) is None  # replay of a fresh packet
    assert rx.accept(forged[0]) is None
    assert rx.accept(bytes(altered)) is None
    assert rx.accept(untagged[0]) is None
    assert rx.accept(stranger[0]) is None
    # window: seq 108 slides it to (100, 108]; seq 100 is now too old, 101 still fresh
    assert rx.accept(codec.encode(message(objs, fields, sender=1, seq=108))[0]) is not None
    assert rx.accept(good[1]) is None
    assert rx.accept(codec.encode(message(objs, fields, sender=1, seq=101))[0]) is not None
    expect = {"accepted": len(good) + 2, "replay": 2, "auth_failed": 2, "auth_missing": 1, "unknown_sender": 1}
    assert {k: v for k, v in rx.counts.items() if v} == expect
    assert rx.rejected == 6


def test_replay_window_wraps_and_tracks_fragments() -> None:
    w = ReplayWindow(4)
    assert w.check_and_update(0, 2**32 - 2, 0)
    assert w.check_and_update(0, 2**32 - 2, 1)
    assert not w.check_and_update(0, 2**32 - 2, 1)
    assert w.check_and_update(0, 1, 0)  # wrapped: newer
    assert w.check_and_update(0, 2**32 - 1, 3)  # within window (top 1, size 4)
    assert not w.check_and_update(0, 2**32 - 3, 0)  # 4 behind: too old
    assert w.check_and_update(5, 2**32 - 3, 0)  # other sender independent


def test_receiver_without_auth_dedups_and_accept_many_merges() -> None:
    codec = Codec(CodecConfig())
    rng = np.random.default_rng(12)
    a = codec.encode(message(objects(rng, 300, lim=100), LEVELS["pos_size"], sender=1, seq=5))
    b = codec.encode(message(objects(rng, 200, lim=100), LEVELS["pos_size"], sender=2, seq=5))
    bad = bytearray(a[1])
    struct.pack_into("<H", bad, HEADER_BYTES + 6, 127)  # confidence 127
    batch = [a[0], b[0], fix_crc(bad), *a[2:], *b[1:], b[0]]
    rx = Receiver(codec)
    msgs = rx.accept_many(batch)
    assert [m.sender_id for m in msgs] == [1, 2]
    ref_a = merge_fragments([decode(codec, p) for i, p in enumerate(a) if i != 1]).objects
    np.testing.assert_array_equal(msgs[0].objects.pos, ref_a.pos)
    assert len(msgs[1].objects) == 200
    assert rx.counts["accepted"] == len(a) - 1 + len(b)
    assert rx.counts["out_of_range"] == 1 and rx.counts["replay"] == 1 and rx.rejected == 2


# ------------------------------------------------------------------ config


def test_config_validation_and_toml_build() -> None:
    cfg = build(CodecConfig, {"layout": "paper", "auth": True, "tag_bytes": 16})
    assert cfg.layout == "paper" and cfg.tag_bytes == 16
    with pytest.raises(ConfigError, match="unknown key"):
        build(CodecConfig, {"mtu": 1500})
    with pytest.raises(ConfigError, match=r"CodecConfig\.layout"):
        CodecConfig(layout="json")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"CodecConfig.tag_bytes must be in \[4, 32\]"):
        CodecConfig(tag_bytes=2)
    with pytest.raises(ConfigError, match="max_payload_bytes"):
        CodecConfig(max_payload_bytes=10)
    with pytest.raises(ConfigError, match="at least 16 bytes"):
        Codec(CodecConfig(auth=True), {0: b"k"})  # 1-byte keys are refused
    with pytest.raises(MessageError) as e:  # auth on, no credentials at all
        Codec(CodecConfig(auth=True)).encode(message(ObjectSet.empty(), Fields.NONE, sender=4))
    assert e.value.reason == "unknown_sender"
    with pytest.raises(MessageError) as e:
        Codec(CodecConfig(auth=True), {0: K16}).encode(message(ObjectSet.empty(), Fields.NONE, sender=4))
    assert e.value.reason == "unknown_sender"
