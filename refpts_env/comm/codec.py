"""Reference-point wire format: exact bytes, MTU-sized self-contained packets, strict decoding.

A :class:`~refpts_env.comm.message.RefPtsMessage` is encoded into one or more
packets. Each packet is a datagram that decodes on its own, so a lost packet
loses only its own objects; a message with no objects is still one packet (a
heartbeat carrying the sender's pose and time). All integers are little-endian.

Packet = header (32 B) + ``n`` object records + CRC32 (4 B) [+ HMAC tag (``tag_bytes``)].

Header, 32 bytes (``struct`` format ``<HBBHIHHHHIiiH``):

====== ==== ========================================================================
offset size field
====== ==== ========================================================================
0      2    magic ``b"RP"``
2      1    version (high nibble, = 1) | layout (low nibble: 0 paper, 1 compact)
3      1    flags: bit0 VEL, bit1 SIZE, bit2 QUERY, bit3 queries are float32,
            bit7 auth tag present; bits 4-6 reserved (0)
4      2    sender id (uint16, at most 32,767)
6      4    sequence number (uint32)
10     2    fragment index (uint16, < fragment count)
12     2    fragment count (uint16, >= 1)
14     2    object count in this packet (uint16)
16     2    query dim D (uint16; 0 iff no QUERY flag)
18     4    timestamp, milliseconds (uint32: 0 to 4,294,967.295 s; 1 ms steps)
22     4    sender pose x, centimetres (int32: +-21,474 km)
26     4    sender pose y, centimetres (int32)
30     2    sender pose yaw, units of 2*pi/65536 rad (uint16, about 0.0055 deg)
====== ==== ========================================================================

The pose's z is not carried (decoded as 0). The CRC32 (``zlib.crc32``) covers
header and records; the optional truncated HMAC-SHA256 tag covers everything
before it. Per-packet fixed cost: 36 B, plus ``tag_bytes`` when auth is on.

Layout ``"paper"`` (reproduces the paper's Table 4 exactly): per object
position 3 x float32 (12 B), + velocity 2 x float32 (8 B), + size l/w/h
3 x float32 (12 B), + queries D x float32. 900 objects cost 10,800 / 18,000 /
21,600 / 28,800 B plus headers. Score, class and yaw are NOT carried: they
decode as score 1.0, class CAR, yaw 0. Decoded ranges: finite, ``|pos| <= 1e4``
m, ``|vel| <= 1e3`` m/s, size in [0, 100] m.

Layout ``"compact"`` (ETSI CPM resolutions, smaller than CPM's UPER encoding):
x, y, z as int16 at 0.01 m (+-327.67 m, relative to the sender), a 16-bit word
with confidence (7 bits, 0-100 %) and class (4 bits, :class:`ObjectClass`),
+ velocity vx, vy int16 at 0.01 m/s (+-327.67 m/s), + size l, w, h uint8 at
0.1 m (0-25.5 m) and yaw uint16 at 0.1 deg (0-359.9), + queries float16 (or
float32, ``CodecConfig.query_dtype``). Bytes per object: 8 / 12 / 13 / 17 (CPM
UPER: about 13 / 18.8 / 17.9 / 23.6), header 36 B per packet (CPM: about 37 B).
Round trips are exact to half a quantization step; float16 queries to a
relative 2**-11 (values beyond +-65504 are refused). Objects outside these
ranges are refused by :meth:`Codec.encode` (``MessageError("out_of_range")``);
:meth:`Codec.encodable` tells a sharing policy which rows can be sent.

Decoding is strict: any malformed, corrupted, inconsistent or out-of-range
packet raises :class:`MessageError` and nothing else.
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np

from refpts_env.comm.auth import ReplayWindow, compute_tag, verify_tag
from refpts_env.comm.message import Fields, RefPtsMessage
from refpts_env.config import ConfigError, check_choice, check_range
from refpts_env.types import ObjectClass, ObjectSet, Pose

#: Reasons a packet can be rejected (``MessageError.reason``).
REASONS: tuple[str, ...] = (
    "bad_type",  # not bytes-like
    "truncated",  # shorter than a header + CRC, or than its object count implies
    "oversized",  # longer than max_payload_bytes, or a message that cannot be packetized
    "bad_magic",
    "bad_version",
    "bad_layout",
    "bad_fields",  # unknown/reserved flag bits, query dim inconsistent with flags, auth flag without auth
    "bad_length",  # longer than its object count implies
    "checksum",
    "non_finite",  # NaN/inf in a decoded or to-be-encoded value
    "out_of_range",  # value outside the layout's documented range, bad fragment index/count, bad class...
    "auth_missing",  # auth on, packet untagged
    "auth_failed",  # tag does not verify
    "unknown_sender",  # auth on, no key for the sender
    "inconsistent",  # packets given as one message do not belong together (decode_message only)
    "replay",  # (seq, fragment) already accepted or older than the replay window (Receiver only)
)

MAGIC = b"RP"
VERSION = 1
LAYOUT_CODES: dict[str, int] = {"paper": 0, "compact": 1}
_LAYOUT_NAMES = {v: k for k, v in LAYOUT_CODES.items()}

_HEADER = struct.Struct("<2sBBHIHHHHIiiH")
#: Header bytes per packet (without CRC and tag).
HEADER_BYTES = _HEADER.size
CRC_BYTES = 4

_FLAG_FIELDS = 0x07
_FLAG_QF32 = 0x08
_FLAG_AUTH = 0x80
_FLAG_RESERVED = 0x70

# Compact layout resolutions.
POS_STEP = 0.01  # m
VEL_STEP = 0.01  # m/s
SIZE_STEP = 0.1  # m
YAW_STEP_DEG = 0.1  # degrees
SCORE_STEP = 0.01
_I16_MAX = 32767  # -32768 is reserved (invalid) so ranges are symmetric
_YAW_CODES = 3600
_N_CLASSES = len(ObjectClass)
_POSE_YAW_UNIT = 2.0 * math.pi / 65536.0


def _yaw_table() -> np.ndarray:
    codes = np.arange(_YAW_CODES)
    table = np.where(codes > _YAW_CODES // 2, codes - _YAW_CODES, codes) * (math.pi / 1800.0)  # (-pi, pi]
    table.flags.writeable = False
    return table


#: Decoded yaw (radians, (-pi, pi]) of each compact yaw code (a read-only constant).
_YAW_OF_CODE = _yaw_table()

# Paper layout sanity limits (float32 values).
PAPER_POS_LIMIT = 1.0e4
PAPER_VEL_LIMIT = 1.0e3
PAPER_SIZE_LIMIT = 100.0

_U16_MAX = 0xFFFF
#: Largest sender id (decoded objects carry it in the int16 ``ObjectSet.source``).
MAX_SENDER_ID = 0x7FFF
_U32_MAX = 0xFFFFFFFF
_I32_MAX = 0x7FFFFFFF


class MessageError(ValueError):
    """A message cannot be encoded, or a packet was rejected.

    Attributes:
        reason: one of :data:`REASONS`.
    """

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass(frozen=True)
class CodecConfig:
    """Wire-format options.

    Attributes:
        layout: ``"paper"`` (float32, the paper's Table 4 sizes) or ``"compact"`` (quantized, CPM resolutions).
        max_payload_bytes: largest packet (header + records + CRC + tag), 64 to 65,507 B; 1,398 B is the
            GeoNetworking payload limit.
        auth: append a truncated HMAC-SHA256 tag to each packet and require it on decode.
        tag_bytes: tag length, 4 to 32 B (counted in every packet).
        replay_window: receiver anti-replay window in sequence numbers, 0 to 65,536 (0 disables).
        query_dtype: wire type of queries in the compact layout (the paper layout always uses float32).
    """

    layout: Literal["paper", "compact"] = "compact"
    max_payload_bytes: int = 1398
    auth: bool = False
    tag_bytes: int = 8
    replay_window: int = 64
    query_dtype: Literal["float16", "float32"] = "float16"

    def __post_init__(self) -> None:
        check_choice("CodecConfig.layout", self.layout, ("paper", "compact"))
        check_choice("CodecConfig.query_dtype", self.query_dtype, ("float16", "float32"))
        check_range("CodecConfig.max_payload_bytes", self.max_payload_bytes, 64, 65507)
        check_range("CodecConfig.tag_bytes", self.tag_bytes, 4, 32)
        check_range("CodecConfig.replay_window", self.replay_window, 0, 65536)
        for name in ("max_payload_bytes", "tag_bytes", "replay_window"):
            if isinstance(getattr(self, name), bool) or not isinstance(getattr(self, name), int):
                raise ConfigError(f"CodecConfig.{name} must be an integer, got {getattr(self, name)!r}")
        if not isinstance(self.auth, bool):
            raise ConfigError(f"CodecConfig.auth must be true or false, got {self.auth!r}")


@dataclass(frozen=True)
class _Layout:
    """Byte offsets of each field inside one object record (all views are strided over records)."""

    bpo: int
    vel_off: int  # -1 when absent
    meta_off: int  # compact only
    size_off: int
    yaw_off: int  # compact only
    q_off: int
    q_dtype: str  # "<f2" / "<f4" / ""
    qdim: int


class PacketHeader(NamedTuple):
    """A packet that passed :meth:`Codec.check_packet` (structure, length, tag, CRC), with its header values."""

    packet: bytes
    layout_code: int
    layout: _Layout
    fields: int
    sender_id: int
    seq: int
    frag_index: int
    frag_count: int
    n_objects: int
    t_ms: int
    x_cm: int
    y_cm: int
    yaw_code: int

    @property
    def message_key(self) -> bytes:
        """What all packets of one message share: every header byte but fragment index and object count."""
        p = self.packet
        return p[:10] + p[12:14] + p[16:HEADER_BYTES]


@dataclass(frozen=True, eq=False)
class DecodedPacket:
    """One decoded packet: its message (only this packet's objects) and its fragment position."""

    message: RefPtsMessage
    frag_index: int
    frag_count: int


def _view(buf: object, off: int, n: int, width: int, dtype: str, stride: int) -> np.ndarray:
    """A strided (n, width) view of one field across ``n`` records of ``stride`` bytes."""
    return np.ndarray((n, width), dtype=dtype, buffer=buf, offset=off, strides=(stride, np.dtype(dtype).itemsize))  # type: ignore[call-overload]


def _is_int(v: object) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


class Codec:
    """Encoder/decoder for reference-point messages (stateless; see :class:`Receiver` for replay state).

    Args:
        cfg: wire-format options.
        keys: per-sender HMAC keys (``sender_id -> key``), required when ``cfg.auth``.
    """

    def __init__(self, cfg: CodecConfig, keys: Mapping[int, bytes] | None = None) -> None:
        if not isinstance(cfg, CodecConfig):
            raise ConfigError(f"cfg must be a CodecConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        self._keys: dict[int, bytes] = {}
        for sid, key in (keys or {}).items():
            if not _is_int(sid) or not 0 <= int(sid) <= MAX_SENDER_ID:
                raise ConfigError(f"keys: sender id must be an integer in [0, 32767], got {sid!r}")
            if not isinstance(key, (bytes, bytearray)) or len(key) == 0:
                raise ConfigError(f"keys[{sid}] must be non-empty bytes")
            self._keys[int(sid)] = bytes(key)
        if cfg.auth and not self._keys:
            raise ConfigError("CodecConfig.auth is true but no keys were given")
        self._trailer = CRC_BYTES + (cfg.tag_bytes if cfg.auth else 0)
        self._layouts: dict[tuple[int, int, int, bool], _Layout] = {}
        self._combos: dict[tuple[int, int, int], tuple[int, _Layout]] = {}

    # ------------------------------------------------------------------ sizes

    def _layout(self, layout_code: int, fields: int, qdim: int, qf32: bool) -> _Layout:
        key = (layout_code, fields, qdim, qf32)
        lay = self._layouts.get(key)
        if lay is None:
            vel, size, query = bool(fields & Fields.VEL), bool(fields & Fields.SIZE), bool(fields & Fields.QUERY)
            if layout_code == LAYOUT_CODES["paper"]:
                off = 12
                vel_off = off if vel else -1
                off += 8 if vel else 0
                size_off = off if size else -1
                off += 12 if size else 0
                meta_off = yaw_off = -1
                q_dtype = "<f4"
            else:
                off = 6
                vel_off = off if vel else -1
                off += 4 if vel else 0
                meta_off = off
                off += 2
                size_off = off if size else -1
                yaw_off = off + 3 if size else -1
                off += 5 if size else 0
                q_dtype = "<f4" if qf32 else "<f2"
            q_off = off if query else -1
            off += qdim * int(q_dtype[-1]) if query else 0
            lay = _Layout(off, vel_off, meta_off, size_off, yaw_off, q_off, q_dtype if query else "", qdim)
            self._layouts[key] = lay
        return lay

    def _own_layout(self, fields: Fields, query_dim: int) -> _Layout:
        if not isinstance(fields, int) or int(fields) & ~_FLAG_FIELDS:
            raise ValueError(f"fields must be a combination of Fields.VEL/SIZE/QUERY, got {fields!r}")
        has_q = bool(fields & Fields.QUERY)
        if not _is_int(query_dim) or query_dim < 0 or (has_q and query_dim < 1):
            raise ValueError(f"query_dim must be an integer >= {1 if has_q else 0}, got {query_dim!r}")
        qdim = int(query_dim) if has_q else 0
        return self._layout(LAYOUT_CODES[self.cfg.layout], int(fields), qdim, self.cfg.query_dtype == "float32")

    def bytes_per_object(self, fields: Fields, query_dim: int = 0) -> int:
        """Record size of one object in this codec's layout (``query_dim`` counts only with Fields.QUERY)."""
        return self._own_layout(fields, query_dim).bpo

    def header_bytes(self) -> int:
        """Fixed bytes per packet: 32 B header + 4 B CRC32 (+ ``tag_bytes`` with auth)."""
        return HEADER_BYTES + self._trailer

    def objects_per_packet(self, fields: Fields, query_dim: int = 0) -> int:
        """Most object records one packet holds (0 if a single record does not fit)."""
        bpo = self.bytes_per_object(fields, query_dim)
        return min((self.cfg.max_payload_bytes - self.header_bytes()) // bpo, _U16_MAX)

    def _check_n(self, n_objects: int) -> int:
        if not _is_int(n_objects) or n_objects < 0:
            raise ValueError(f"n_objects must be a non-negative integer, got {n_objects!r}")
        return int(n_objects)

    def packet_count(self, n_objects: int, fields: Fields, query_dim: int = 0) -> int:
        """Packets :meth:`encode` produces for ``n_objects`` (1 for an empty message).

        Raises:
            ValueError: if one object record cannot fit in ``max_payload_bytes``.
        """
        n = self._check_n(n_objects)
        k = self.objects_per_packet(fields, query_dim)
        if k < 1:
            raise ValueError(
                f"one object ({self.bytes_per_object(fields, query_dim)} B) does not fit in "
                f"max_payload_bytes={self.cfg.max_payload_bytes} with {self.header_bytes()} B of header"
            )
        return max(1, -(-n // k))

    def message_bytes(self, n_objects: int, fields: Fields, query_dim: int = 0) -> int:
        """Exact total length of all packets :meth:`encode` produces for ``n_objects``."""
        n = self._check_n(n_objects)
        return n * self.bytes_per_object(fields, query_dim) + self.packet_count(n, fields, query_dim) * (
            self.header_bytes()
        )

    def max_objects(self, budget_bytes: int, fields: Fields, query_dim: int = 0, per_packet_overhead: int = 0) -> int:
        """Most objects whose packets, each plus ``per_packet_overhead`` bytes, fit in ``budget_bytes``.

        Returns 0 when not even one object fits (an empty heartbeat may still fit: check
        ``message_bytes(0, ...)``); 0 as well if a record cannot fit in a packet at all.
        """
        if not _is_int(budget_bytes) and not isinstance(budget_bytes, float):
            raise ValueError(f"budget_bytes must be a number, got {budget_bytes!r}")
        if not _is_int(per_packet_overhead) or per_packet_overhead < 0:
            raise ValueError(f"per_packet_overhead must be a non-negative integer, got {per_packet_overhead!r}")
        if isinstance(budget_bytes, float) and not math.isfinite(budget_bytes):
            if budget_bytes > 0:
                raise ValueError("budget_bytes must be finite")
            return 0
        budget = math.floor(budget_bytes)
        k = self.objects_per_packet(fields, query_dim)
        if budget <= 0 or k < 1:
            return 0
        bpo = self.bytes_per_object(fields, query_dim)
        fixed = self.header_bytes() + int(per_packet_overhead)
        full_cost = k * bpo + fixed
        full, rem = divmod(budget, full_cost)
        extra = max(0, (rem - fixed) // bpo)  # < k because rem < full_cost
        n = full * k + extra
        return min(n, _U16_MAX * k)  # fragment count is a uint16

    # ------------------------------------------------------------ validation

    def encodable(self, objects: ObjectSet, fields: Fields) -> np.ndarray:
        """Boolean mask of rows this layout can encode (finite and within its ranges) for ``fields``."""
        n = len(objects)
        ok = np.ones(n, dtype=bool)
        for name, arr in self._field_arrays(objects, fields):
            ok &= self._row_ok(name, arr)
        return ok

    def _field_arrays(self, objects: ObjectSet, fields: Fields) -> list[tuple[str, np.ndarray]]:
        out = [("pos", objects.pos)]
        if fields & Fields.VEL:
            out.append(("vel", objects.vel))
        if fields & Fields.SIZE:
            out.append(("size", objects.size))
            if self.cfg.layout == "compact":
                out.append(("yaw", objects.yaw[:, None]))
        if self.cfg.layout == "compact":
            out.append(("score", objects.score[:, None]))
            out.append(("cls", objects.cls[:, None].astype(np.float64)))
        if fields & Fields.QUERY and objects.query is not None:
            out.append(("query", objects.query))
        return out

    def _row_ok(self, name: str, a: np.ndarray) -> np.ndarray:
        with np.errstate(invalid="ignore", over="ignore"):
            fin = np.isfinite(a).all(axis=1)
            if self.cfg.layout == "paper":
                f = a.astype(np.float32)
                ok = np.isfinite(f).all(axis=1)
                if name == "pos":
                    ok &= (np.abs(f) <= PAPER_POS_LIMIT).all(axis=1)
                elif name == "vel":
                    ok &= (np.abs(f) <= PAPER_VEL_LIMIT).all(axis=1)
                elif name == "size":
                    ok &= ((f >= 0) & (f <= PAPER_SIZE_LIMIT)).all(axis=1)
                return fin & ok
            if name == "pos" or name == "vel":
                ok = (np.abs(np.rint(a / POS_STEP)) <= _I16_MAX).all(axis=1)
            elif name == "size":
                c = np.rint(a / SIZE_STEP)
                ok = ((c >= 0) & (c <= 255)).all(axis=1)
            elif name == "score":
                c = np.rint(a / SCORE_STEP)
                ok = ((c >= 0) & (c <= 100)).all(axis=1)
            elif name == "cls":
                ok = ((a >= 0) & (a < _N_CLASSES)).all(axis=1)
            elif name == "query" and self.cfg.query_dtype == "float16":
                ok = np.isfinite(a.astype(np.float16)).all(axis=1)
            else:
                ok = np.ones(a.shape[0], dtype=bool)
            return fin & ok

    def _validate_objects(self, objects: ObjectSet, fields: Fields) -> None:
        for name, arr in self._field_arrays(objects, fields):
            with np.errstate(invalid="ignore"):
                bad_fin = ~np.isfinite(arr).all(axis=1)
            if bad_fin.any():
                row = int(np.flatnonzero(bad_fin)[0])
                raise MessageError("non_finite", f"objects.{name} has a NaN/inf value at row {row}")
            bad = ~self._row_ok(name, arr)
            if bad.any():
                row = int(np.flatnonzero(bad)[0])
                raise MessageError(
                    "out_of_range",
                    f"objects.{name} at row {row} = {arr[row].tolist()} is outside the {self.cfg.layout} range "
                    f"({self._range_text(name)})",
                )

    def _range_text(self, name: str) -> str:
        if self.cfg.layout == "paper":
            return {
                "pos": f"|x|,|y|,|z| <= {PAPER_POS_LIMIT:g} m",
                "vel": f"|v| <= {PAPER_VEL_LIMIT:g} m/s",
                "size": f"0 <= l,w,h <= {PAPER_SIZE_LIMIT:g} m",
            }.get(name, "finite float32")
        return {
            "pos": "|x|,|y|,|z| <= 327.67 m relative to the sender",
            "vel": "|vx|,|vy| <= 327.67 m/s",
            "size": "0 <= l,w,h <= 25.5 m",
            "score": "0 <= score <= 1",
            "cls": f"0 <= cls < {_N_CLASSES} (ObjectClass)",
            "query": "|q| <= 65504 (float16)",
        }.get(name, "finite")

    # ---------------------------------------------------------------- encode

    def encode(self, msg: RefPtsMessage) -> list[bytes]:
        """Encode a message into self-contained packets, each at most ``max_payload_bytes`` long.

        Objects are packed greedily (all packets full but the last); an empty message gives one packet.

        Raises:
            MessageError: ``non_finite`` / ``out_of_range`` naming the offending field and row, ``bad_fields``
                for inconsistent fields/queries, ``oversized`` if a record or the message cannot be packetized,
                ``unknown_sender`` if auth is on and there is no key for the sender.
        """
        if not isinstance(msg, RefPtsMessage):
            raise MessageError("bad_type", f"encode needs a RefPtsMessage, got {type(msg).__name__}")
        fields = msg.fields
        if not isinstance(fields, int) or int(fields) & ~_FLAG_FIELDS:
            raise MessageError("bad_fields", f"msg.fields must combine Fields.VEL/SIZE/QUERY, got {fields!r}")
        fields = Fields(int(fields))
        objs = msg.objects
        if not isinstance(objs, ObjectSet):
            raise MessageError("bad_type", f"msg.objects must be an ObjectSet, got {type(objs).__name__}")
        n = len(objs)
        qdim = 0
        if fields & Fields.QUERY:
            if objs.query is None or objs.query.shape[1] < 1:
                raise MessageError("bad_fields", "msg.fields has QUERY but msg.objects.query is missing or has D=0")
            qdim = int(objs.query.shape[1])
            if qdim > _U16_MAX:
                raise MessageError("oversized", f"query dim {qdim} exceeds 65535")
        header_vals = self._header_values(msg)
        lay = self._own_layout(fields, qdim)
        k = self.objects_per_packet(fields, qdim)
        if k < 1:
            raise MessageError(
                "oversized",
                f"one object ({lay.bpo} B) does not fit in max_payload_bytes={self.cfg.max_payload_bytes} "
                f"with {self.header_bytes()} B of header and trailer",
            )
        n_packets = max(1, -(-n // k))
        if n_packets > _U16_MAX:
            raise MessageError("oversized", f"{n} objects need {n_packets} packets; at most 65535")
        records = self._records(objs, fields, lay, n)
        key = b""
        if self.cfg.auth:
            key = self._keys.get(msg.sender_id, b"")
            if not key:
                raise MessageError("unknown_sender", f"no auth key for sender {msg.sender_id}")
        flags = int(fields) | (_FLAG_QF32 if lay.q_dtype == "<f4" else 0) | (_FLAG_AUTH if self.cfg.auth else 0)
        ver_layout = (VERSION << 4) | LAYOUT_CODES[self.cfg.layout]
        sender, seq, t_ms, x_cm, y_cm, yaw_code = header_vals
        packets: list[bytes] = []
        bpo = lay.bpo
        for i in range(n_packets):
            lo, hi = i * k, min(n, (i + 1) * k)
            head = _HEADER.pack(
                MAGIC, ver_layout, flags, sender, seq, i, n_packets, hi - lo, qdim, t_ms, x_cm, y_cm, yaw_code
            )
            body = head + records[lo * bpo : hi * bpo]
            body += zlib.crc32(body).to_bytes(4, "little")
            if key:
                body += compute_tag(key, body, self.cfg.tag_bytes)
            packets.append(body)
        return packets

    def _header_values(self, msg: RefPtsMessage) -> tuple[int, int, int, int, int, int]:
        if not _is_int(msg.sender_id) or not 0 <= msg.sender_id <= MAX_SENDER_ID:
            raise MessageError("out_of_range", f"msg.sender_id must be an integer in [0, 32767], got {msg.sender_id!r}")
        if not _is_int(msg.seq) or msg.seq < 0:
            raise MessageError("out_of_range", f"msg.seq must be a non-negative integer, got {msg.seq!r}")
        seq = int(msg.seq) & _U32_MAX  # sequence numbers wrap at 2**32
        t = msg.timestamp
        if isinstance(t, bool) or not isinstance(t, (int, float, np.floating, np.integer)) or not math.isfinite(t):
            raise MessageError("non_finite", f"msg.timestamp must be a finite number, got {t!r}")
        t_ms = round(float(t) * 1000.0)
        if not 0 <= t_ms <= _U32_MAX:
            raise MessageError("out_of_range", f"msg.timestamp must be in [0, 4294967.295] s, got {t!r}")
        p = msg.sender_pose
        if not isinstance(p, Pose):
            raise MessageError("bad_type", f"msg.sender_pose must be a Pose, got {type(p).__name__}")
        vals = []
        for name in ("x", "y", "yaw"):
            v = getattr(p, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v):
                raise MessageError("non_finite", f"msg.sender_pose.{name} must be a finite number, got {v!r}")
            vals.append(float(v))
        x_cm, y_cm = round(vals[0] * 100.0), round(vals[1] * 100.0)
        if abs(x_cm) > _I32_MAX or abs(y_cm) > _I32_MAX:
            raise MessageError("out_of_range", f"msg.sender_pose x/y must be within +-21474836.47 m, got {vals[:2]}")
        yaw_code = round((vals[2] % (2.0 * math.pi)) / _POSE_YAW_UNIT) & _U16_MAX
        return int(msg.sender_id), seq, t_ms, x_cm, y_cm, yaw_code

    def _records(self, objs: ObjectSet, fields: Fields, lay: _Layout, n: int) -> bytes:
        """Quantize and pack all records; a cheap combined range check, detailed diagnosis only on failure."""
        if n == 0:
            return b""
        buf = np.zeros(n * lay.bpo, dtype=np.uint8)
        bpo = lay.bpo
        ok = True
        # NaN fails every comparison below, so one max/min per group covers finiteness and range.
        with np.errstate(invalid="ignore", over="ignore"):
            if self.cfg.layout == "paper":
                cols = (
                    [objs.pos] + ([objs.vel] if lay.vel_off >= 0 else []) + ([objs.size] if lay.size_off >= 0 else [])
                )
                a32 = np.concatenate(cols, axis=1, dtype="<f4") if len(cols) > 1 else objs.pos.astype("<f4")
                if n:
                    ok = bool(np.abs(a32[:, :3]).max() <= PAPER_POS_LIMIT)
                    if lay.vel_off >= 0:
                        ok &= bool(np.abs(a32[:, 3:5]).max() <= PAPER_VEL_LIMIT)
                    if lay.size_off >= 0:
                        sz = a32[:, lay.size_off // 4 : lay.size_off // 4 + 3]
                        ok &= bool(sz.min() >= 0.0) & bool(sz.max() <= PAPER_SIZE_LIMIT)
                if lay.q_off < 0:
                    if not ok:
                        self._validate_objects(objs, fields)
                    return a32.tobytes()
                _view(buf, 0, n, a32.shape[1], "<f4", bpo)[:] = a32
            else:
                m = 5 if lay.vel_off >= 0 else 3
                ints = np.empty((n, m))
                ints[:, :3] = objs.pos
                if m == 5:
                    ints[:, 3:] = objs.vel
                np.rint(np.multiply(ints, 1.0 / POS_STEP, out=ints), out=ints)  # VEL_STEP == POS_STEP
                conf = np.rint(objs.score * (1.0 / SCORE_STEP))
                if n:
                    ok = bool(np.abs(ints).max() <= _I16_MAX)
                    ok &= bool(conf.min() >= 0) & bool(conf.max() <= 100)
                    ok &= bool(objs.cls.min() >= 0) & bool(objs.cls.max() < _N_CLASSES)
                if lay.size_off >= 0:
                    sz = np.rint(objs.size * (1.0 / SIZE_STEP))
                    ydeg = objs.yaw * (1800.0 / math.pi)
                    if n:
                        ok &= bool(sz.min() >= 0) & bool(sz.max() <= 255) & bool(np.abs(ydeg).max() < 1e15)
                if ok:
                    _view(buf, 0, n, m, "<i2", bpo)[:] = ints
                    meta = conf.astype(np.uint16) | (objs.cls.astype(np.uint16) << 7)
                    _view(buf, lay.meta_off, n, 1, "<u2", bpo)[:, 0] = meta
                    if lay.size_off >= 0:
                        _view(buf, lay.size_off, n, 3, "u1", bpo)[:] = sz
                        _view(buf, lay.yaw_off, n, 1, "<u2", bpo)[:, 0] = np.rint(ydeg).astype(np.int64) % _YAW_CODES
            if lay.q_off >= 0:
                q = objs.query.astype(lay.q_dtype)  # type: ignore[union-attr]
                if n and not np.isfinite(q).all():
                    ok = False
                _view(buf, lay.q_off, n, lay.qdim, lay.q_dtype, bpo)[:] = q
        if not ok:
            self._validate_objects(objs, fields)
            raise MessageError("out_of_range", "objects outside the layout's range")  # unreachable in practice
        return buf.tobytes()

    # ---------------------------------------------------------------- decode

    def decode(self, packet: bytes) -> RefPtsMessage:
        """Decode one packet into a message holding only this packet's objects (stateless).

        Decoded objects carry ``source = sender_id``, ``gt_id = -1``, ``age = 0``; fields not carried are zero
        (score 1.0 and class CAR in the paper layout, which carries neither).

        Raises:
            MessageError: whatever is wrong with the packet (see :data:`REASONS`); never another exception.
        """
        return self.decode_packet(packet).message

    def decode_packet(self, packet: bytes) -> DecodedPacket:
        """Like :meth:`decode`, also returning the fragment index and count."""
        hdr = self.check_packet(packet)
        return DecodedPacket(self.decode_checked([hdr]), hdr.frag_index, hdr.frag_count)

    def decode_message(self, packets: Sequence[bytes]) -> RefPtsMessage:
        """Decode several packets of ONE message (same sender, seq, fields) into one message, in one numpy pass.

        Equivalent to decoding each packet and concatenating their objects in the given order, but much faster
        for many packets. Any bad packet fails the whole call (use :class:`Receiver` to drop only bad packets).

        Raises:
            MessageError: a packet is bad (its reason), or the packets do not belong to one message
                (``"inconsistent"``: different sender/seq/layout/fields/pose/time, or a repeated fragment).
        """
        if isinstance(packets, (bytes, bytearray, memoryview)):
            raise MessageError("bad_type", "decode_message needs a sequence of packets, got a single buffer")
        return self.decode_checked([self.check_packet(p) for p in packets])

    def check_packet(self, packet: bytes) -> PacketHeader:
        """Check everything about a packet except its object values: structure, length, tag, CRC, fragment.

        Raises:
            MessageError: see :data:`REASONS`.
        """
        if isinstance(packet, (bytearray, memoryview)):
            try:
                packet = bytes(packet)
            except (TypeError, ValueError, BufferError) as e:  # e.g. a non-contiguous memoryview
                raise MessageError("bad_type", f"packet buffer unusable: {e}") from None
        if not isinstance(packet, bytes):
            raise MessageError("bad_type", f"packet must be bytes, got {type(packet).__name__}")
        size = len(packet)
        if size < HEADER_BYTES + CRC_BYTES:
            raise MessageError("truncated", f"{size} B is shorter than header + CRC ({HEADER_BYTES + CRC_BYTES} B)")
        if size > self.cfg.max_payload_bytes:
            raise MessageError("oversized", f"{size} B exceeds max_payload_bytes={self.cfg.max_payload_bytes}")
        (magic, ver_layout, flags, sender, seq, frag_i, frag_n, n, qdim, t_ms, x_cm, y_cm, yaw_code) = (
            _HEADER.unpack_from(packet)
        )
        if magic != MAGIC:
            raise MessageError("bad_magic", f"magic {magic!r} != {MAGIC!r}")
        # Valid (version/layout, flags, query dim) combinations are few: cache them (failures are never cached).
        combo = self._combos.get((ver_layout, flags, qdim))
        if combo is None:
            combo = self._header_layout(ver_layout, flags, qdim, sender)
            self._combos[(ver_layout, flags, qdim)] = combo
        layout_code, lay = combo
        trailer = self._trailer
        expected = HEADER_BYTES + n * lay.bpo + trailer
        if size < expected:
            raise MessageError("truncated", f"{size} B < {expected} B implied by {n} objects of {lay.bpo} B")
        if size > expected:
            raise MessageError("bad_length", f"{size} B > {expected} B implied by {n} objects of {lay.bpo} B")
        crc_end = size - (trailer - CRC_BYTES)
        if self.cfg.auth:
            key = self._keys.get(sender)
            if key is None:
                raise MessageError("unknown_sender", f"no key for sender {sender}")
            if not verify_tag(key, packet[:crc_end], packet[crc_end:], self.cfg.tag_bytes):
                raise MessageError("auth_failed", f"tag does not verify for sender {sender}")
        body_end = crc_end - CRC_BYTES
        if zlib.crc32(packet[:body_end]) != int.from_bytes(packet[body_end:crc_end], "little"):
            raise MessageError("checksum", "CRC32 mismatch")
        if sender > MAX_SENDER_ID:
            raise MessageError("out_of_range", f"sender id {sender} > {MAX_SENDER_ID}")
        if frag_n < 1 or frag_i >= frag_n:
            raise MessageError("out_of_range", f"fragment index {frag_i} not in [0, count={frag_n})")
        return PacketHeader(
            packet, layout_code, lay, flags & _FLAG_FIELDS, sender, seq, frag_i, frag_n, n, t_ms, x_cm, y_cm, yaw_code
        )

    def _header_layout(self, ver_layout: int, flags: int, qdim: int, sender: int) -> tuple[int, _Layout]:
        """Validate version, layout, flags and query dim; return (layout code, record layout)."""
        if ver_layout >> 4 != VERSION:
            raise MessageError("bad_version", f"version {ver_layout >> 4} != {VERSION}")
        layout_code = ver_layout & 0x0F
        if layout_code not in _LAYOUT_NAMES:
            raise MessageError("bad_layout", f"unknown layout code {layout_code}")
        if flags & _FLAG_RESERVED:
            raise MessageError("bad_fields", f"reserved flag bits set (flags=0x{flags:02x})")
        has_q = bool(flags & Fields.QUERY)
        qf32 = bool(flags & _FLAG_QF32)
        if has_q != (qdim > 0):
            raise MessageError("bad_fields", f"query dim {qdim} inconsistent with QUERY flag {has_q}")
        if qf32 and not has_q:
            raise MessageError("bad_fields", "float32-query flag set without QUERY")
        if has_q and layout_code == LAYOUT_CODES["paper"] and not qf32:
            raise MessageError("bad_fields", "paper layout queries must be float32")
        tagged = bool(flags & _FLAG_AUTH)
        if tagged and not self.cfg.auth:
            raise MessageError("bad_fields", "packet carries an auth tag but this codec has auth off")
        if self.cfg.auth and not tagged:
            raise MessageError("auth_missing", f"untagged packet from sender {sender}")
        lay = self._layout(layout_code, flags & _FLAG_FIELDS, qdim, qf32)
        if HEADER_BYTES + lay.bpo + self._trailer > self.cfg.max_payload_bytes:
            raise MessageError("out_of_range", f"query dim {qdim} makes one record ({lay.bpo} B) exceed a packet")
        return layout_code, lay

    def decode_checked(self, headers: Sequence[PacketHeader]) -> RefPtsMessage:
        """Decode the object values of packets already passed by :meth:`check_packet`, all of one message.

        Raises:
            MessageError: a value is non-finite or out of range, or the packets are ``"inconsistent"``.
        """
        if not headers:
            raise MessageError("inconsistent", "no packets to decode")
        h0 = headers[0]
        if len(headers) == 1:
            buf, base, n = h0.packet, HEADER_BYTES, h0.n_objects
        else:
            key0 = h0.message_key
            frags = set()
            for h in headers:
                if h.message_key != key0 or h.frag_index in frags:
                    raise MessageError(
                        "inconsistent",
                        f"packet (sender {h.sender_id}, seq {h.seq}, fragment {h.frag_index}) does not belong with "
                        f"(sender {h0.sender_id}, seq {h0.seq}) or repeats a fragment",
                    )
                frags.add(h.frag_index)
            bpo = h0.layout.bpo
            buf = b"".join([h.packet[HEADER_BYTES : HEADER_BYTES + h.n_objects * bpo] for h in headers])
            base, n = 0, sum(h.n_objects for h in headers)
        objects = self._decode_records(buf, base, h0.layout_code, h0.layout, n, h0.sender_id)
        return RefPtsMessage(
            sender_id=h0.sender_id,
            seq=h0.seq,
            timestamp=h0.t_ms / 1000.0,
            sender_pose=Pose(h0.x_cm * 0.01, h0.y_cm * 0.01, _wrap(h0.yaw_code * _POSE_YAW_UNIT)),
            fields=Fields(h0.fields),
            objects=objects,
        )

    def _decode_records(self, buf: bytes, h: int, layout_code: int, lay: _Layout, n: int, sender: int) -> ObjectSet:
        """Values of ``n`` contiguous records starting at byte ``h`` of ``buf``, range-checked."""
        if n == 0:  # heartbeat; strided views at offsets past the buffer would be refused by numpy
            return ObjectSet.empty(query_dim=lay.qdim if lay.q_off >= 0 else None)
        with np.errstate(all="ignore"):  # NaN payloads (even signalling ones) are reported below, not warned
            return self._decode_values(buf, h, layout_code, lay, n, sender)

    def _decode_values(self, buf: bytes, h: int, layout_code: int, lay: _Layout, n: int, sender: int) -> ObjectSet:
        bpo = lay.bpo
        vel = size = None
        if layout_code == LAYOUT_CODES["paper"]:
            n_f = (lay.q_off if lay.q_off >= 0 else bpo) // 4
            vals = _view(buf, h, n, n_f, "<f4", bpo).astype(np.float64)
            mag = np.abs(vals)  # NaN fails every comparison: one max per group covers finiteness and range
            if not mag[:, :3].max() <= PAPER_POS_LIMIT:
                raise MessageError("non_finite" if not np.isfinite(vals).all() else "out_of_range", "bad position")
            pos = vals[:, :3]
            if lay.vel_off >= 0:
                if not mag[:, 3:5].max() <= PAPER_VEL_LIMIT:
                    raise MessageError("non_finite" if not np.isfinite(vals).all() else "out_of_range", "bad velocity")
                vel = vals[:, 3:5]
            if lay.size_off >= 0:
                size = vals[:, lay.size_off // 4 : lay.size_off // 4 + 3]
                if not (size.min() >= 0.0 and size.max() <= PAPER_SIZE_LIMIT):
                    raise MessageError("non_finite" if not np.isfinite(vals).all() else "out_of_range", "bad size")
            yaw = np.zeros(n)
            score = np.ones(n)
            cls = np.zeros(n, np.int16)
        else:
            m = 5 if lay.vel_off >= 0 else 3
            ints = _view(buf, h, n, m, "<i2", bpo)
            if ints.min() == -32768:
                raise MessageError("out_of_range", "position/velocity code -32768 is reserved")
            scaled = ints * POS_STEP  # VEL_STEP == POS_STEP
            pos = scaled[:, :3]
            if m == 5:
                vel = scaled[:, 3:]
            meta = _view(buf, h + lay.meta_off, n, 1, "<u2", bpo)[:, 0]
            conf = meta & 0x7F
            # class codes >= 7 or reserved bits (11-15) set <=> meta >= 7 << 7
            if conf.max() > 100 or meta.max() >= _N_CLASSES << 7:
                raise MessageError("out_of_range", "confidence > 100, unknown class code, or reserved bits set")
            score = conf * SCORE_STEP
            cls = (meta >> 7).astype(np.int16)
            yaw = np.zeros(n)
            if lay.size_off >= 0:
                size = _view(buf, h + lay.size_off, n, 3, "u1", bpo) * SIZE_STEP
                ycode = _view(buf, h + lay.yaw_off, n, 1, "<u2", bpo)[:, 0]
                if ycode.max() >= _YAW_CODES:
                    raise MessageError("out_of_range", "yaw code >= 3600")
                yaw = _YAW_OF_CODE.take(ycode)
        query = None
        if lay.q_off >= 0:
            q = _view(buf, h + lay.q_off, n, lay.qdim, lay.q_dtype, bpo)
            query = q.astype(np.float32)
            if not np.isfinite(query).all():
                raise MessageError("non_finite", "NaN/inf in a query")
        return ObjectSet(
            pos=pos,
            vel=np.zeros((n, 2)) if vel is None else vel,
            size=np.zeros((n, 3)) if size is None else size,
            yaw=yaw,
            score=score,
            cls=cls,
            query=query,
            source=np.full(n, sender, np.int16),
        )


class Receiver:
    """One receiving agent's packet intake (stateful; one per receiving agent).

    Every packet goes through :meth:`Codec.check_packet` (structure, length, tag,
    CRC), then, if ``replay_window > 0``, a per-sender anti-replay window over
    (seq, fragment) (only packets that passed authentication move it), then the
    value checks. Outcomes are counted per packet in :attr:`counts`:
    ``"accepted"`` plus one key per rejection reason in :data:`REASONS` (all
    present from the start, at 0).

    Args:
        codec: the codec (and its keys) to decode with.
    """

    def __init__(self, codec: Codec) -> None:
        self.codec = codec
        self.counts: dict[str, int] = {"accepted": 0, **dict.fromkeys(REASONS, 0)}
        self._window = ReplayWindow(codec.cfg.replay_window) if codec.cfg.replay_window > 0 else None
        self.last_error: MessageError | None = None

    def _reject(self, e: MessageError) -> None:
        self.counts[e.reason] = self.counts.get(e.reason, 0) + 1
        self.last_error = e

    def _check(self, packet: bytes) -> PacketHeader | None:
        try:
            hdr = self.codec.check_packet(packet)
        except MessageError as e:
            self._reject(e)
            return None
        if self._window is not None and not self._window.check_and_update(hdr.sender_id, hdr.seq, hdr.frag_index):
            self._reject(
                MessageError(
                    "replay", f"sender {hdr.sender_id} seq {hdr.seq} fragment {hdr.frag_index} already seen or too old"
                )
            )
            return None
        return hdr

    def accept_packet(self, packet: bytes) -> DecodedPacket | None:
        """Like :meth:`accept`, also returning the fragment index and count."""
        hdr = self._check(packet)
        if hdr is None:
            return None
        try:
            msg = self.codec.decode_checked([hdr])
        except MessageError as e:
            self._reject(e)
            return None
        self.counts["accepted"] += 1
        return DecodedPacket(msg, hdr.frag_index, hdr.frag_count)

    def accept(self, packet: bytes) -> RefPtsMessage | None:
        """Decode and check one packet; None (and a counted reason) when it is rejected."""
        dec = self.accept_packet(packet)
        return None if dec is None else dec.message

    def accept_many(self, packets: Sequence[bytes]) -> list[RefPtsMessage]:
        """Accept a batch of packets (any senders, any order): one merged message per (sender, seq).

        Same checks and counts as calling :meth:`accept` on each packet, but the object values of all
        good packets of one message are decoded in one numpy pass. Messages come out in order of their
        first packet; objects in packet order.
        """
        groups: dict[bytes, list[PacketHeader]] = {}
        for p in packets:
            hdr = self._check(p)
            if hdr is not None:
                groups.setdefault(hdr.message_key, []).append(hdr)
        out: list[RefPtsMessage] = []
        for hdrs in groups.values():
            try:
                out.append(self.codec.decode_checked(hdrs))
                self.counts["accepted"] += len(hdrs)
                continue
            except MessageError:
                pass
            good = []  # some packet's values are bad: find which, keep the others
            for h in hdrs:
                try:
                    good.append(self.codec.decode_checked([h]))
                    self.counts["accepted"] += 1
                except MessageError as e:
                    self._reject(e)
            if good:
                out.append(merge_fragments(good))
        return out

    @property
    def rejected(self) -> int:
        """Total rejected packets, all reasons."""
        return sum(v for k, v in self.counts.items() if k != "accepted")


def _wrap(a: float | np.ndarray) -> float | np.ndarray:
    """Wrap to (-pi, pi] (scalar in, scalar out)."""
    w = math.pi - np.mod(math.pi - np.asarray(a, dtype=np.float64), 2.0 * math.pi)
    return float(w) if np.ndim(w) == 0 else w


def merge_fragments(messages: Sequence[RefPtsMessage]) -> RefPtsMessage:
    """Concatenate the objects of decoded packets of one message (same sender and seq), in the given order.

    Raises:
        ValueError: on an empty list or packets of different senders / sequence numbers / fields.
    """
    if not messages:
        raise ValueError("merge_fragments needs at least one message")
    first = messages[0]
    for m in messages[1:]:
        if (m.sender_id, m.seq, m.fields) != (first.sender_id, first.seq, first.fields):
            raise ValueError(
                f"cannot merge packets of (sender, seq, fields) {(m.sender_id, m.seq, m.fields)} and "
                f"{(first.sender_id, first.seq, first.fields)}"
            )
    objects = ObjectSet.concat([m.objects for m in messages])
    return RefPtsMessage(first.sender_id, first.seq, first.timestamp, first.sender_pose, first.fields, objects)
