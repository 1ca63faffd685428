"""Reference-point wire format: exact bytes, MTU-sized self-contained packets, strict decoding.

A :class:`~refpts_env.comm.message.RefPtsMessage` is encoded into one or more
packets. Each packet is a datagram that decodes on its own, so a lost packet
loses only its own objects; a message with no objects is still one packet (a
heartbeat carrying the sender's pose and time).

Packet = header (32 B) + ``n`` object records + CRC32 (4 B) [+ HMAC tag (``tag_bytes``)]; per-packet
fixed cost 36 B, plus ``tag_bytes`` when auth is on. The header, its flags and :class:`MessageError`
are defined in :mod:`refpts_env.comm.framing`; the records by the layout strategies of
:mod:`refpts_env.comm.layouts` (``"paper"``: float32, the paper's Table 4 sizes; ``"compact"``:
quantized at ETSI CPM resolutions), picked once from ``CodecConfig.layout`` (encoding) or from each
packet's layout code (decoding: a codec decodes every layout).

Encoding: :meth:`Codec.encode`. Objects outside the layout's ranges are refused
(``MessageError("out_of_range")``); :meth:`Codec.encodable` tells a sharing policy which rows can be sent.

Decoding is one path in two steps, the one :class:`~refpts_env.comm.receiver.Receiver` uses:
:meth:`Codec.check_packet` checks everything about a packet but its object values (structure, length,
tag, CRC, fragment) and returns its :class:`PacketHeader`; :meth:`Codec.decode_checked` decodes the values
of checked packets of one message (one or many, in one numpy pass). The Receiver puts its anti-replay
window between the two steps and counts outcomes: take packets off the channel through it. Decoding is
strict: any malformed, corrupted, inconsistent or out-of-range packet raises :class:`MessageError` and
nothing else.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from refpts_env.comm.auth import compute_tag, verify_tag
from refpts_env.comm.framing import (
    CRC_BYTES,
    FLAG_AUTH,
    FLAG_FIELDS,
    FLAG_QF32,
    FLAG_RESERVED,
    HEADER,
    HEADER_BYTES,
    MAGIC,
    MAX_SENDER_ID,
    U16_MAX,
    VERSION,
    PacketHeader,
    header_values,
    is_int,
)
from refpts_env.comm.layouts import LAYOUT_BY_CODE, LAYOUTS, QUERY_DTYPES, RecordFormat, RecordLayout
from refpts_env.comm.message import REASONS, Fields, MessageError, RefPtsMessage
from refpts_env.config import ConfigError, check_choice, check_range
from refpts_env.types import ObjectSet

__all__ = ["HEADER_BYTES", "REASONS", "Codec", "CodecConfig", "MessageError", "PacketHeader"]


@dataclass(frozen=True)
class CodecConfig:
    """Wire-format options.

    Attributes:
        layout: a :data:`~refpts_env.comm.layouts.LAYOUTS` name: ``"paper"`` (float32, the paper's Table 4
            sizes) or ``"compact"`` (quantized, CPM resolutions).
        max_payload_bytes: largest packet (header + records + CRC + tag), 64 to 65,507 B; 1,398 B is the
            GeoNetworking payload limit.
        auth: append a truncated HMAC-SHA256 tag to each packet and require it on decode.
        tag_bytes: tag length, 4 to 32 B (counted in every packet).
        replay_window: receiver anti-replay window in sequence numbers, 0 to 65,536 (0 disables).
        query_dtype: wire type of queries in the compact layout, a :data:`~refpts_env.comm.layouts.QUERY_DTYPES`
            name (``"float16"`` or ``"float32"``; the paper layout always uses float32).
    """

    layout: str = "compact"
    max_payload_bytes: int = 1398
    auth: bool = False
    tag_bytes: int = 8
    replay_window: int = 64
    query_dtype: str = "float16"

    def __post_init__(self) -> None:
        check_choice("CodecConfig.layout", self.layout, LAYOUTS)
        check_choice("CodecConfig.query_dtype", self.query_dtype, QUERY_DTYPES)
        check_range("CodecConfig.max_payload_bytes", self.max_payload_bytes, 64, 65507)
        check_range("CodecConfig.tag_bytes", self.tag_bytes, 4, 32)
        check_range("CodecConfig.replay_window", self.replay_window, 0, 65536)
        for name in ("max_payload_bytes", "tag_bytes", "replay_window"):
            if isinstance(getattr(self, name), bool) or not isinstance(getattr(self, name), int):
                raise ConfigError(f"CodecConfig.{name} must be an integer, got {getattr(self, name)!r}")
        if not isinstance(self.auth, bool):
            raise ConfigError(f"CodecConfig.auth must be true or false, got {self.auth!r}")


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
            if not is_int(sid) or not 0 <= int(sid) <= MAX_SENDER_ID:
                raise ConfigError(f"keys: sender id must be an integer in [0, 32767], got {sid!r}")
            if not isinstance(key, (bytes, bytearray)) or len(key) == 0:
                raise ConfigError(f"keys[{sid}] must be non-empty bytes")
            self._keys[int(sid)] = bytes(key)
        if cfg.auth and not self._keys:
            raise ConfigError("CodecConfig.auth is true but no keys were given")
        self._trailer = CRC_BYTES + (cfg.tag_bytes if cfg.auth else 0)
        self._layout = LAYOUTS[cfg.layout]
        self._q_dtype = self._layout.wire_query_dtype(cfg.query_dtype)
        # Record formats and valid (version/layout, flags, query dim) header combinations are few: cache them.
        self._formats: dict[tuple[int, int, int, str], RecordFormat] = {}
        self._combos: dict[tuple[int, int, int], tuple[RecordLayout, RecordFormat]] = {}

    @property
    def layout(self) -> RecordLayout:
        """The record layout this codec encodes with."""
        return self._layout

    # ------------------------------------------------------------------ sizes

    def _format(self, layout: RecordLayout, fields: int, qdim: int, q_dtype: str) -> RecordFormat:
        key = (layout.code, fields, qdim, q_dtype)
        fmt = self._formats.get(key)
        if fmt is None:
            fmt = self._formats[key] = layout.record_format(fields, qdim, q_dtype)
        return fmt

    def _own_format(self, fields: Fields, query_dim: int) -> RecordFormat:
        if not isinstance(fields, int) or int(fields) & ~FLAG_FIELDS:
            raise ValueError(f"fields must be a combination of Fields.VEL/SIZE/QUERY, got {fields!r}")
        has_q = bool(fields & Fields.QUERY)
        if not is_int(query_dim) or query_dim < 0 or (has_q and query_dim < 1):
            raise ValueError(f"query_dim must be an integer >= {1 if has_q else 0}, got {query_dim!r}")
        return self._format(self._layout, int(fields), int(query_dim) if has_q else 0, self._q_dtype)

    def bytes_per_object(self, fields: Fields, query_dim: int = 0) -> int:
        """Record size of one object in this codec's layout (``query_dim`` counts only with Fields.QUERY)."""
        return self._own_format(fields, query_dim).bpo

    def header_bytes(self) -> int:
        """Fixed bytes per packet: 32 B header + 4 B CRC32 (+ ``tag_bytes`` with auth)."""
        return HEADER_BYTES + self._trailer

    def objects_per_packet(self, fields: Fields, query_dim: int = 0) -> int:
        """Most object records one packet holds (0 if a single record does not fit)."""
        bpo = self.bytes_per_object(fields, query_dim)
        return min((self.cfg.max_payload_bytes - self.header_bytes()) // bpo, U16_MAX)

    def _check_n(self, n_objects: int) -> int:
        if not is_int(n_objects) or n_objects < 0:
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
        if not is_int(budget_bytes) and not isinstance(budget_bytes, float):
            raise ValueError(f"budget_bytes must be a number, got {budget_bytes!r}")
        if not is_int(per_packet_overhead) or per_packet_overhead < 0:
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
        return min(n, U16_MAX * k)  # fragment count is a uint16

    def encodable(self, objects: ObjectSet, fields: Fields) -> np.ndarray:
        """Boolean mask of rows this layout can encode (finite and within its ranges) for ``fields``."""
        return self._layout.encodable(objects, fields, self._q_dtype)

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
        if not isinstance(fields, int) or int(fields) & ~FLAG_FIELDS:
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
            if qdim > U16_MAX:
                raise MessageError("oversized", f"query dim {qdim} exceeds 65535")
        head = header_values(msg)
        fmt = self._own_format(fields, qdim)
        k = self.objects_per_packet(fields, qdim)
        if k < 1:
            raise MessageError(
                "oversized",
                f"one object ({fmt.bpo} B) does not fit in max_payload_bytes={self.cfg.max_payload_bytes} "
                f"with {self.header_bytes()} B of header and trailer",
            )
        n_packets = max(1, -(-n // k))
        if n_packets > U16_MAX:
            raise MessageError("oversized", f"{n} objects need {n_packets} packets; at most 65535")
        records = self._layout.encode_records(objs, fields, fmt)
        key = b""
        if self.cfg.auth:
            key = self._keys.get(msg.sender_id, b"")
            if not key:
                raise MessageError("unknown_sender", f"no auth key for sender {msg.sender_id}")
        flags = int(fields) | (FLAG_QF32 if fmt.q_dtype == "<f4" else 0) | (FLAG_AUTH if self.cfg.auth else 0)
        return self._packetize(records, fmt.bpo, n, k, n_packets, flags, qdim, head, key)

    def _packetize(
        self,
        records: bytes,
        bpo: int,
        n: int,
        k: int,
        n_packets: int,
        flags: int,
        qdim: int,
        head: tuple[int, int, int, int, int, int],
        key: bytes,
    ) -> list[bytes]:
        """Split packed records into packets of at most ``k`` records: header + records + CRC [+ tag]."""
        ver_layout = (VERSION << 4) | self._layout.code
        sender, seq, t_ms, x_cm, y_cm, yaw_code = head
        packets: list[bytes] = []
        for i in range(n_packets):
            lo, hi = i * k, min(n, (i + 1) * k)
            body = HEADER.pack(
                MAGIC, ver_layout, flags, sender, seq, i, n_packets, hi - lo, qdim, t_ms, x_cm, y_cm, yaw_code
            )
            body += records[lo * bpo : hi * bpo]
            body += zlib.crc32(body).to_bytes(4, "little")
            if key:
                body += compute_tag(key, body, self.cfg.tag_bytes)
            packets.append(body)
        return packets

    # ---------------------------------------------------------------- decode

    def check_packet(self, packet: bytes) -> PacketHeader:
        """Check everything about a packet except its object values: structure, length, tag, CRC, fragment.

        The first of the two decoding steps (then :meth:`decode_checked`).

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
            HEADER.unpack_from(packet)
        )
        if magic != MAGIC:
            raise MessageError("bad_magic", f"magic {magic!r} != {MAGIC!r}")
        combo = self._combos.get((ver_layout, flags, qdim))
        if combo is None:  # failures are never cached
            combo = self._combos[(ver_layout, flags, qdim)] = self._header_format(ver_layout, flags, qdim, sender)
        layout, fmt = combo
        trailer = self._trailer
        expected = HEADER_BYTES + n * fmt.bpo + trailer
        if size < expected:
            raise MessageError("truncated", f"{size} B < {expected} B implied by {n} objects of {fmt.bpo} B")
        if size > expected:
            raise MessageError("bad_length", f"{size} B > {expected} B implied by {n} objects of {fmt.bpo} B")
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
            packet, layout, fmt, flags & FLAG_FIELDS, sender, seq, frag_i, frag_n, n, t_ms, x_cm, y_cm, yaw_code
        )

    def _header_format(self, ver_layout: int, flags: int, qdim: int, sender: int) -> tuple[RecordLayout, RecordFormat]:
        """Validate version, layout, flags and query dim; return (record layout, record format)."""
        if ver_layout >> 4 != VERSION:
            raise MessageError("bad_version", f"version {ver_layout >> 4} != {VERSION}")
        layout = LAYOUT_BY_CODE.get(ver_layout & 0x0F)
        if layout is None:
            raise MessageError("bad_layout", f"unknown layout code {ver_layout & 0x0F}")
        if flags & FLAG_RESERVED:
            raise MessageError("bad_fields", f"reserved flag bits set (flags=0x{flags:02x})")
        has_q = bool(flags & Fields.QUERY)
        qf32 = bool(flags & FLAG_QF32)
        if has_q != (qdim > 0):
            raise MessageError("bad_fields", f"query dim {qdim} inconsistent with QUERY flag {has_q}")
        if qf32 and not has_q:
            raise MessageError("bad_fields", "float32-query flag set without QUERY")
        q_dtype = QUERY_DTYPES["float32" if qf32 else "float16"]
        if has_q and q_dtype not in layout.query_dtypes:
            raise MessageError("bad_fields", f"{layout.name} layout queries must be {layout.query_dtype_text()}")
        tagged = bool(flags & FLAG_AUTH)
        if tagged and not self.cfg.auth:
            raise MessageError("bad_fields", "packet carries an auth tag but this codec has auth off")
        if self.cfg.auth and not tagged:
            raise MessageError("auth_missing", f"untagged packet from sender {sender}")
        fmt = self._format(layout, flags & FLAG_FIELDS, qdim, q_dtype)
        if HEADER_BYTES + fmt.bpo + self._trailer > self.cfg.max_payload_bytes:
            raise MessageError("out_of_range", f"query dim {qdim} makes one record ({fmt.bpo} B) exceed a packet")
        return layout, fmt

    def decode_checked(self, headers: Sequence[PacketHeader]) -> RefPtsMessage:
        """Decode the object values of packets already passed by :meth:`check_packet`, all of one message.

        The second decoding step: one numpy pass over all the packets' records, objects in the given order.
        Decoded objects carry ``source = sender_id``, ``gt_id = -1``, ``age = 0``; fields not carried are
        zero (score 1.0 and class CAR in the paper layout, which carries neither).

        Raises:
            MessageError: a value is non-finite or out of range, or the packets are ``"inconsistent"``
                (different sender/seq/layout/fields/pose/time, or a repeated fragment; or none at all).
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
            bpo = h0.record.bpo
            buf = b"".join([h.packet[HEADER_BYTES : HEADER_BYTES + h.n_objects * bpo] for h in headers])
            base, n = 0, sum(h.n_objects for h in headers)
        objects = h0.layout.decode_records(buf, base, h0.record, n, h0.sender_id)
        return RefPtsMessage(
            sender_id=h0.sender_id,
            seq=h0.seq,
            timestamp=h0.t_ms / 1000.0,
            sender_pose=h0.sender_pose(),
            fields=Fields(h0.fields),
            objects=objects,
        )
