"""The speed changes of issue 13 compute exactly what the code they replaced computed.

None of them reorders a floating-point sum, so every check here is bit for bit (no tolerance):

* ``RecordLayout.encodable``: the min/max shortcut equals the per-row masks on random and edge values.
* ``PacketHeader.sender_pose``: Python's float ``%`` equals ``wrap_angle`` for every yaw code.
* ``kalman.update``: ``I - K H`` written by column blocks equals the broadcast-copy reference.
* ``decode_records`` and ``Detector.detect`` build their sets unvalidated: they equal validated sets.
* ``DecodeCache``: receivers sharing one decode return the same messages and counts as receivers
  decoding alone; shared arrays are read-only; decode errors are counted by every receiver.
* ``MotionCheckCache``: fusions sharing check (b) return the same points and counts as fusions checking
  alone, also when receivers miss messages (they then hold different previous reports).
"""

from __future__ import annotations

import zlib

import numpy as np
import pytest
from conftest import assert_identical
from test_perception import car, make_world, truck

from refpts_env.comm.codec import Codec, CodecConfig
from refpts_env.comm.framing import HEADER_BYTES, POSE_YAW_UNIT, PacketHeader
from refpts_env.comm.layouts import LAYOUTS
from refpts_env.comm.message import Fields, RefPtsMessage
from refpts_env.comm.receiver import DecodeCache, Receiver
from refpts_env.fusion import FusionConfig, ReceivedRefPts, RefPtsFusion, VisibleRegion
from refpts_env.fusion.plausibility import MotionCheckCache
from refpts_env.geometry import wrap_angle
from refpts_env.perception.detector import Detector
from refpts_env.perception.profiles import PROFILES
from refpts_env.tracking.kalman import matmul, solve_spd, update
from refpts_env.types import ObjectSet, Pose

FIELDS = (Fields.NONE, Fields.VEL, Fields.SIZE, Fields.VEL | Fields.SIZE)
_RANGE_EDGES = (327.67, 327.675, 327.665, -327.675, 327.68, 25.5, 25.55, 25.45, 1.005, 1.0, -0.005, -0.0049)
EDGES = np.array(
    [*_RANGE_EDGES, 1e4, 1e4 + 1e-3, 1000.0, 1000.0001, 100.0, 100.00001, np.nan, np.inf, -np.inf, 0.0, -0.0, 1e39]
)


def _objects(rng: np.random.Generator, n: int, edgy: bool) -> ObjectSet:
    def col(k: int, scale: float) -> np.ndarray:
        a = rng.normal(0.0, scale, (n, k))
        if edgy:
            m = rng.random((n, k)) < 0.3
            a[m] = rng.choice(EDGES, int(m.sum()))
        return a

    return ObjectSet(
        pos=col(3, 200.0),
        vel=col(2, 200.0),
        size=np.abs(col(3, 15.0)) * rng.choice([1.0, -1.0]),
        yaw=col(1, 3.0)[:, 0],
        score=col(1, 0.6)[:, 0] + 0.5,
        cls=rng.integers(-1, 9, n).astype(np.int16),
    )


@pytest.mark.parametrize("edgy", [False, True])
def test_encodable_shortcut_equals_the_per_row_masks(edgy: bool) -> None:
    rng = np.random.default_rng(7 + edgy)
    all_ok = 0
    for _ in range(400):
        objs = _objects(rng, int(rng.integers(0, 6)), edgy)
        for lay in LAYOUTS.values():
            for f in FIELDS:
                got = lay.encodable(objs, f, "<f4")
                ref = np.ones(len(objs), bool)
                for name, arr in lay._field_arrays(objs, f):
                    ref &= lay._row_ok(name, arr, "<f4")
                assert got.dtype == bool and np.array_equal(got, ref), (lay.name, f)
                all_ok += bool(len(objs) and ref.all())
    assert all_ok > 50  # the shortcut itself was taken often


def test_sender_pose_wraps_every_yaw_code_as_wrap_angle() -> None:
    codes = np.arange(65536)
    ref = np.array([float(wrap_angle(c * POSE_YAW_UNIT)) for c in codes.tolist()])
    got = np.array(
        [PacketHeader.sender_pose(_Hdr(int(c))).yaw for c in codes]  # type: ignore[arg-type]
    )
    assert got.tobytes() == ref.tobytes()


class _Hdr:
    """The fields ``PacketHeader.sender_pose`` reads."""

    def __init__(self, yaw_code: int) -> None:
        self.x_cm, self.y_cm, self.yaw_code = 12345, -678, yaw_code


def _update_reference(x: np.ndarray, p: np.ndarray, z: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """kalman.update as it was before issue 13 (``I - K H`` by a broadcast copy), on the library's BLAS-free
    products and solve."""
    k = z.shape[1]
    s = p[:, :k, :k] + r
    pht = p[:, :, :k]
    gain = solve_spd(s, np.swapaxes(pht, 1, 2)).swapaxes(1, 2)
    x_new = x + matmul(gain, (z - x[:, :k])[:, :, None])[:, :, 0]
    ikh = np.broadcast_to(np.eye(4), p.shape).copy()
    ikh[:, :, :k] -= gain
    return x_new, matmul(matmul(ikh, p), np.swapaxes(ikh, 1, 2)) + matmul(matmul(gain, r), np.swapaxes(gain, 1, 2))


@pytest.mark.parametrize("k", [2, 4])
def test_kalman_update_is_bit_identical_to_the_reference(k: int) -> None:
    rng = np.random.default_rng(k)
    for n in (0, 1, 3, 17):
        a = rng.normal(size=(n, 4, 4))
        p = a @ np.swapaxes(a, 1, 2) + np.eye(4)
        x, z = rng.normal(size=(n, 4)), rng.normal(size=(n, k))
        r = np.diag(rng.uniform(0.1, 2.0, k))
        assert_identical(update(x, p, z, r), _update_reference(x, p, z, r))


def _validated(o: ObjectSet) -> ObjectSet:
    return ObjectSet(**{k: getattr(o, k) for k in vars(o)})


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_decoded_sets_are_canonical(layout: str) -> None:
    codec = Codec(CodecConfig(layout=layout))  # type: ignore[arg-type]
    rx = Receiver(codec)
    rng = np.random.default_rng(1)
    for seq, f in enumerate(FIELDS):
        n = 30
        objs = ObjectSet(
            pos=np.column_stack([rng.uniform(-80, 80, (n, 2)), rng.uniform(0, 2, n)]),
            vel=rng.normal(0, 9, (n, 2)),
            size=rng.uniform(1, 12, (n, 3)),
            yaw=rng.uniform(-3, 3, n),
            score=rng.uniform(0, 1, n),
            cls=rng.integers(0, 7, n).astype(np.int16),
        )
        (msg,) = rx.accept_many(codec.encode(RefPtsMessage(2, seq, 0.0, Pose(1.0, 2.0, 0.3), f, objs)))
        assert_identical(vars(msg.objects), vars(_validated(msg.objects)))


@pytest.mark.parametrize("profile", ["lidar_long", "lidar_short", "camera_mono", "radar", "perfect"])
def test_detections_are_canonical(profile: str) -> None:
    rows = [car(0, 0)] + [car(8.0 * i - 40, 3.5 * (i % 3 - 1), 0.1 * i, 20.0, 0.5) for i in range(12)]
    world = make_world([*rows, truck(30, 3.5), truck(-25, -3.5)])
    det = Detector(PROFILES[profile])
    rng = np.random.default_rng(4)
    n_seen = 0
    for _ in range(20):
        out = det.detect(world, 0, rng)
        assert_identical(vars(out), vars(_validated(out)))
        n_seen += len(out)
    assert n_seen > 20


def _broadcast(codec: Codec, n_senders: int, seq: int, rng: np.random.Generator) -> list[bytes]:
    packets: list[bytes] = []
    for s in range(1, n_senders + 1):
        n = int(rng.integers(0, 120))  # up to several packets per message
        objs = ObjectSet(
            pos=np.column_stack([rng.uniform(-90, 90, (n, 2)), np.zeros(n)]),
            vel=rng.normal(0, 9, (n, 2)),
            size=rng.uniform(1, 12, (n, 3)),
            yaw=rng.uniform(-3, 3, n),
            score=rng.uniform(0, 1, n),
            cls=rng.integers(0, 7, n).astype(np.int16),
        )
        msg = RefPtsMessage(s, seq, 1.0, Pose(3.0 * s, -1.0, 0.1 * s), Fields.VEL, objs)
        packets += codec.encode(msg, now=1.0)
    return packets


def _with_nan_position(packet: bytes) -> bytes:
    """A paper-layout packet (no auth) whose first x is NaN, re-sealed with a valid CRC."""
    body = bytearray(packet[:-4])
    body[HEADER_BYTES : HEADER_BYTES + 4] = np.float32(np.nan).tobytes()
    return bytes(body) + zlib.crc32(bytes(body)).to_bytes(4, "little")


def test_shared_decode_cache_gives_what_separate_receivers_give() -> None:
    codec = Codec(CodecConfig(layout="paper"))
    cache = DecodeCache(max_entries=8)
    shared = [Receiver(codec, own_id=j, senders=range(7), decode_cache=cache) for j in (0, 6)]
    alone = [Receiver(codec, own_id=j, senders=range(7)) for j in (0, 6)]
    rng = np.random.default_rng(5)
    n_msgs = n_shared = bad_sent = 0
    for frame in range(6):
        packets = _broadcast(codec, 5, frame, rng)
        packets[1] = _with_nan_position(packets[1])  # the value check fails for every receiver
        lost = rng.random(len(packets)) < 0.2
        for j in range(2):
            inbox = [p for p, gone in zip(packets, lost, strict=True) if not (gone and j == 1)]
            bad_sent += packets[1] in inbox
            got = shared[j].accept_many(inbox, now=1.0)
            ref = alone[j].accept_many(inbox, now=1.0)
            assert len(got) == len(ref)
            for a, b in zip(got, ref, strict=True):
                pa, pb = a.sender_pose, b.sender_pose
                assert (a.sender_id, a.seq, a.timestamp, a.fields) == (b.sender_id, b.seq, b.timestamp, b.fields)
                assert (pa.x, pa.y, pa.yaw, pa.z) == (pb.x, pb.y, pb.yaw, pb.z)
                assert_identical(vars(a.objects), vars(b.objects))
                if any(a is m for m in cache._messages.values()):  # shared between receivers: read-only
                    assert not any(v.flags.writeable for v in vars(a.objects).values() if v is not None)
                    n_shared += 1
            assert shared[j].counts == alone[j].counts
            n_msgs += len(got)
    n_bad = sum(rx.counts["non_finite"] for rx in shared)
    assert n_msgs > 40 and n_shared > 20 and n_bad == bad_sent >= 8  # every receiver counted every bad packet
    assert len(cache._messages) <= 8


def test_decode_cache_serves_one_codec() -> None:
    cache = DecodeCache()
    a, b = Codec(CodecConfig()), Codec(CodecConfig())
    objs = ObjectSet.empty()
    (pkt,) = a.encode(RefPtsMessage(1, 0, 0.0, Pose(0.0, 0.0, 0.0), Fields.NONE, objs))
    Receiver(a, own_id=0, decode_cache=cache).accept_many([pkt])
    with pytest.raises(ValueError, match="one codec"):
        Receiver(b, own_id=2, decode_cache=cache).accept_many([pkt])
    with pytest.raises(ValueError, match="max_entries"):
        DecodeCache(0)


def _senders_frame(rng: np.random.Generator, k: int, xy0: np.ndarray, vel: np.ndarray) -> list[ReceivedRefPts]:
    """Frame ``k`` of three senders reporting the same 30 objects (each from its own pose), some jumping."""
    out = []
    for s in (1, 2, 3):
        pose = Pose(10.0 * s, -5.0 * s, 0.3 * s)
        world = xy0 + vel * (0.2 * k) + rng.normal(0.0, 0.05, xy0.shape)
        jump = rng.random(len(xy0)) < 0.1  # implausible displacements: check (b) rejects them
        world[jump] += rng.normal(0.0, 6.0, (int(jump.sum()), 2))
        c, sn = np.cos(pose.yaw), np.sin(pose.yaw)
        dx, dy = world[:, 0] - pose.x, world[:, 1] - pose.y
        local = np.column_stack([c * dx + sn * dy, -sn * dx + c * dy])
        v_local = np.column_stack([c * vel[:, 0] + sn * vel[:, 1], -sn * vel[:, 0] + c * vel[:, 1]])
        n = len(xy0)
        objs = ObjectSet(
            pos=np.column_stack([local, np.zeros(n)]),
            vel=v_local,
            size=np.tile([4.5, 1.9, 1.6], (n, 1)),
            yaw=np.zeros(n),
            score=np.full(n, 0.8),
            cls=np.zeros(n, np.int16),
        )
        out.append(ReceivedRefPts(s, pose, 0.2 * k, Fields.VEL | Fields.SIZE, objs))
    return out


def test_shared_motion_check_gives_what_separate_fusions_give() -> None:
    cfg = FusionConfig(method="refpts_vs")
    cache = MotionCheckCache(max_entries=16)
    shared = [RefPtsFusion(cfg, 0, motion_cache=cache) for _ in range(3)]
    alone = [RefPtsFusion(cfg, 0) for _ in range(3)]
    rng = np.random.default_rng(11)
    xy0, vel = rng.uniform(-40.0, 40.0, (30, 2)), rng.normal(0.0, 8.0, (30, 2))
    region = VisibleRegion(range_m=150.0)
    own = ObjectSet.empty()
    rejected = 0
    for k in range(12):
        frame = _senders_frame(rng, k, xy0, vel)
        for j in range(3):
            # Receiver 0 gets everything; the others miss messages, so their previous reports differ.
            got = [m for m in frame if j == 0 or rng.random() > 0.3]
            pose = Pose(0.0, 0.0, 0.0)
            a = shared[j].fuse(own, pose, got, 0.2 * k, region)
            b = alone[j].fuse(own, pose, got, 0.2 * k, region)
            assert_identical(vars(a.objects), vars(b.objects))
            assert a.stats.as_dict() == b.stats.as_dict()
            rejected += a.stats.n_rejected_motion
    assert rejected > 20  # the check ran and rejected points
    assert cache.hits > 20 and cache.misses > 20  # shared pairs and receivers' own pairs both occurred
    assert len(cache._results) <= 16
    assert not any(v.flags.writeable for v in cache._results.values())


def test_motion_check_cache_serves_one_configuration() -> None:
    cache = MotionCheckCache()
    rng = np.random.default_rng(3)
    xy0, vel = rng.uniform(-40.0, 40.0, (5, 2)), rng.normal(0.0, 8.0, (5, 2))
    first = RefPtsFusion(FusionConfig(method="refpts_v"), 0, motion_cache=cache)
    other = RefPtsFusion(FusionConfig(method="refpts_v"), 0, motion_cache=cache)  # an equal but distinct config
    for k in range(2):
        first.fuse(ObjectSet.empty(), Pose(0.0, 0.0, 0.0), _senders_frame(rng, k, xy0, vel), 0.2 * k, WIDE_REGION)
    other.fuse(ObjectSet.empty(), Pose(0.0, 0.0, 0.0), _senders_frame(rng, 0, xy0, vel), 0.0, WIDE_REGION)
    with pytest.raises(ValueError, match="one plausibility configuration"):
        other.fuse(ObjectSet.empty(), Pose(0.0, 0.0, 0.0), _senders_frame(rng, 1, xy0, vel), 0.2, WIDE_REGION)
    with pytest.raises(ValueError, match="max_entries"):
        MotionCheckCache(0)


WIDE_REGION = VisibleRegion(range_m=150.0)
