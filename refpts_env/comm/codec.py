"""Reference-point wire format: exact bytes, MTU-sized self-contained packets, strict decoding.

A :class:`~refpts_env.comm.message.RefPtsMessage` is encoded into one or more
packets. Each packet is a datagram that decodes on its own, so a lost packet
loses only its own objects; a message with no objects is still one packet (a
heartbeat carrying the sender's pose and time).

Packet = header (32 B) + ``n`` object records + CRC32 (4 B) [+ security trailer]; per-packet fixed cost
36 B, plus the trailer when ``auth`` is on: ``tag_bytes`` for ``auth_scheme = "hmac"``, 82 B for
``"ecdsa"`` (190 B in the packets that carry the sender's full certificate, about once a second). The
header, its flags and :class:`MessageError` are defined in :mod:`refpts_env.comm.framing`; the records by
the layout strategies of :mod:`refpts_env.comm.layouts` (``"paper"``: float32, the paper's Table 4 sizes;
``"compact"``: quantized at ETSI CPM resolutions), picked once from ``CodecConfig.layout`` (encoding) or
from each packet's layout code (decoding: a codec decodes every layout).

Credentials are not the codec's: a sender signs with its own :class:`~refpts_env.comm.auth.PacketSigner`
(``encode(msg, signer)``) and a receiver verifies with its own
:class:`~refpts_env.comm.auth.PacketVerifier` (``check_packet(packet, verifier)``);
:func:`refpts_env.comm.security.build_credentials` makes them for a scenario. A codec built with
``keys`` holds an HMAC keyring and uses it when no credentials are given (tests and tools).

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

from refpts_env.comm import signing
from refpts_env.comm.auth import HmacAuth, PacketSigner, PacketVerifier
from refpts_env.comm.framing import (
    CRC_BYTES,
    FLAG_AUTH,
    FLAG_FIELDS,
    FLAG_QF32,
    FLAG_RESERVED,
    FLAG_SIGNED,
    HEADER,
    HEADER_BYTES,
    MAGIC,
    MAX_SENDER_ID,
    U16_MAX,
    VERSION,
    PacketHeader,
    header_values,
    is_int,
    wire_pose,
)
from refpts_env.comm.keys import KEY_SOURCES, SECRET_ENV
from refpts_env.comm.layouts import LAYOUT_BY_CODE, LAYOUTS, QUERY_DTYPES, RecordFormat, RecordLayout
from refpts_env.comm.message import REASONS, Fields, MessageError, RefPtsMessage
from refpts_env.config import ConfigError, check_choice, check_range
from refpts_env.types import ObjectSet

__all__ = ["AUTH_SCHEMES", "HEADER_BYTES", "REASONS", "Codec", "CodecConfig", "MessageError", "PacketHeader"]

#: ``CodecConfig.auth_scheme`` values.
AUTH_SCHEMES: tuple[str, ...] = ("hmac", "ecdsa")
#: Most cached header formats (a flood of distinct headers must not grow memory).
FORMAT_CACHE_SIZE = 64
#: ``zlib.crc32`` of any bytes followed by their own little-endian CRC32 (the CRC-32 residue): appending 4
#: bytes is a bijection of the CRC register, so this value occurs for the correct CRC and for no other.
_CRC_RESIDUE = 0x2144DF1C
#: The ``Fields`` value of each combination of field bits (an enum call per message costs more than the lookup).
_FIELDS_OF_BITS: tuple[Fields, ...] = tuple(Fields(i) for i in range(FLAG_FIELDS + 1))
_QUERY_BIT = int(Fields.QUERY)
#: Shortest packet: header + CRC.
_MIN_PACKET = HEADER_BYTES + CRC_BYTES
_new_tuple = tuple.__new__


@dataclass(frozen=True)
class CodecConfig:
    """Wire-format and packet-security options.

    Attributes:
        layout: a :data:`~refpts_env.comm.layouts.LAYOUTS` name: ``"paper"`` (float32, the paper's Table 4
            sizes) or ``"compact"`` (quantized, CPM resolutions).
        max_payload_bytes: largest packet (header + records + CRC + trailer), 64 to 65,507 B; 1,398 B is the
            GeoNetworking payload limit.
        auth: secure every packet (``auth_scheme``) and require it on decode.
        auth_scheme: ``"hmac"``: a truncated HMAC-SHA256 tag under one group key (channel integrity; any key
            holder can sign as anyone); ``"ecdsa"``: an ECDSA P-256 signature by the sender's own key with
            its certificate, as IEEE 1609.2 (each agent can sign only as itself; needs ``cryptography``).
        tag_bytes: HMAC tag length, 4 to 32 B (counted in every packet).
        key_source: where keys come from (:mod:`refpts_env.comm.keys`): ``"random"`` (the OS's CSPRNG,
            fresh each episode), ``"secret"`` (derived from the user secret in the environment variable
            ``secret_env``), ``"insecure_seed"`` (derived from the episode seed: INSECURE, for tests that
            need byte-identical packets).
        secret_env: name of the environment variable holding the secret for ``key_source = "secret"``.
        cert_interval_s: ECDSA: senders attach their full certificate to their first packet and then at
            most this often (0: every packet), a digest otherwise (0 to 60 s).
        replay_window: receiver anti-replay window in sequence numbers, 0 to 65,536 (0 disables).
        max_time_delta_s: receivers reject packets whose timestamp is older than this (F2MD's maximum
            time delta; 0 disables), 0 to 60 s.
        max_future_s: ... or ahead of the receiver's clock by more than this, 0 to 10 s.
        query_dtype: wire type of queries in the compact layout, a :data:`~refpts_env.comm.layouts.QUERY_DTYPES`
            name (``"float16"`` or ``"float32"``; the paper layout always uses float32).
    """

    layout: str = "compact"
    max_payload_bytes: int = 1398
    auth: bool = False
    auth_scheme: str = "hmac"
    tag_bytes: int = 8
    key_source: str = "random"
    secret_env: str = SECRET_ENV
    cert_interval_s: float = 1.0
    replay_window: int = 64
    max_time_delta_s: float = 1.1
    max_future_s: float = 0.05
    query_dtype: str = "float16"

    def __post_init__(self) -> None:
        check_choice("CodecConfig.layout", self.layout, LAYOUTS)
        check_choice("CodecConfig.query_dtype", self.query_dtype, QUERY_DTYPES)
        check_choice("CodecConfig.auth_scheme", self.auth_scheme, AUTH_SCHEMES)
        check_choice("CodecConfig.key_source", self.key_source, KEY_SOURCES)
        check_range("CodecConfig.max_payload_bytes", self.max_payload_bytes, 64, 65507)
        check_range("CodecConfig.tag_bytes", self.tag_bytes, 4, 32)
        check_range("CodecConfig.replay_window", self.replay_window, 0, 65536)
        check_range("CodecConfig.cert_interval_s", self.cert_interval_s, 0.0, 60.0)
        check_range("CodecConfig.max_time_delta_s", self.max_time_delta_s, 0.0, 60.0)
        check_range("CodecConfig.max_future_s", self.max_future_s, 0.0, 10.0)
        for name in ("max_payload_bytes", "tag_bytes", "replay_window"):
            if isinstance(getattr(self, name), bool) or not isinstance(getattr(self, name), int):
                raise ConfigError(f"CodecConfig.{name} must be an integer, got {getattr(self, name)!r}")
        if not isinstance(self.auth, bool):
            raise ConfigError(f"CodecConfig.auth must be true or false, got {self.auth!r}")
        if not isinstance(self.secret_env, str) or not self.secret_env:
            raise ConfigError(f"CodecConfig.secret_env must name an environment variable, got {self.secret_env!r}")

    @property
    def auth_flag(self) -> int:
        """The header flag of this configuration's security trailer (0 without auth)."""
        if not self.auth:
            return 0
        return FLAG_AUTH if self.auth_scheme == "hmac" else FLAG_SIGNED

    @property
    def trailer_bytes(self) -> tuple[int, int]:
        """(usual, largest) security trailer length per packet: 0, the HMAC tag, or the ECDSA trailer
        with a certificate digest / with the full certificate."""
        if not self.auth:
            return 0, 0
        if self.auth_scheme == "hmac":
            return self.tag_bytes, self.tag_bytes
        return signing.TRAILER_DIGEST_BYTES, signing.TRAILER_CERT_BYTES


class _BoundedCache(dict):
    """A dict that forgets its oldest entry beyond ``maxsize`` (insertion order)."""

    def __init__(self, maxsize: int) -> None:
        super().__init__()
        self.maxsize = maxsize

    def put(self, key: object, value: object) -> None:
        if key not in self and len(self) >= self.maxsize:
            del self[next(iter(self))]
        self[key] = value


class Codec:
    """Encoder/decoder for reference-point messages (stateless; see :class:`Receiver` for replay state).

    Args:
        cfg: wire-format options.
        keys: an HMAC keyring (one group key, or ``sender_id -> key``; keys of at least 16 bytes) used
            to sign and verify when a call gives no credentials; only with ``auth_scheme = "hmac"``.

    Raises:
        ConfigError: on short keys, bad sender ids, or keys with a non-HMAC scheme.
    """

    def __init__(self, cfg: CodecConfig, keys: bytes | Mapping[int, bytes] | None = None) -> None:
        if not isinstance(cfg, CodecConfig):
            raise ConfigError(f"cfg must be a CodecConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        self._keyring: HmacAuth | None = None
        if keys is not None:
            if cfg.auth_scheme != "hmac":
                raise ConfigError("Codec keys are HMAC keys; with auth_scheme 'ecdsa' give each call its credentials")
            self._keyring = HmacAuth(keys, cfg.tag_bytes)
        self._flag = cfg.auth_flag
        self._trailer, self._trailer_max = (CRC_BYTES + t for t in cfg.trailer_bytes)
        self._layout = LAYOUTS[cfg.layout]
        self._ver_layout = (VERSION << 4) | self._layout.code
        self._auth = cfg.auth
        self._max_bytes = cfg.max_payload_bytes
        self._q_dtype = self._layout.wire_query_dtype(cfg.query_dtype)
        # Record formats and valid (version/layout, flags, query dim) header combinations are few: cache them,
        # bounded, so that a flood of distinct (even CRC-valid) headers cannot grow memory.
        self._formats = _BoundedCache(FORMAT_CACHE_SIZE)
        self._combos = _BoundedCache(FORMAT_CACHE_SIZE)
        # (fields bits, query dim) -> (record format, objects per packet, header flags) of encode.
        self._plans = _BoundedCache(FORMAT_CACHE_SIZE)

    @property
    def layout(self) -> RecordLayout:
        """The record layout this codec encodes with."""
        return self._layout

    # ------------------------------------------------------------------ sizes

    def _format(self, layout: RecordLayout, fields: int, qdim: int, q_dtype: str) -> RecordFormat:
        key = (layout.code, fields, qdim, q_dtype)
        fmt = self._formats.get(key)
        if fmt is None:
            fmt = layout.record_format(fields, qdim, q_dtype)
            self._formats.put(key, fmt)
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
        """Fixed bytes per packet: 32 B header + 4 B CRC32 (+ the usual security trailer with auth).

        With ECDSA, a packet that carries the sender's full certificate is
        ``TRAILER_CERT_BYTES - TRAILER_DIGEST_BYTES`` (108 B) longer.
        """
        return HEADER_BYTES + self._trailer

    def objects_per_packet(self, fields: Fields, query_dim: int = 0) -> int:
        """Most object records one packet holds (0 if a single record does not fit), room left for the
        largest trailer."""
        bpo = self.bytes_per_object(fields, query_dim)
        return min((self.cfg.max_payload_bytes - HEADER_BYTES - self._trailer_max) // bpo, U16_MAX)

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
                f"max_payload_bytes={self.cfg.max_payload_bytes} with {HEADER_BYTES + self._trailer_max} B of "
                "header and trailer"
            )
        return max(1, -(-n // k))

    def message_bytes(self, n_objects: int, fields: Fields, query_dim: int = 0) -> int:
        """Exact total length of all packets :meth:`encode` produces for ``n_objects`` (with ECDSA: when
        none carries the full certificate)."""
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

    def encode(self, msg: RefPtsMessage, signer: PacketSigner | None = None, now: float | None = None) -> list[bytes]:
        """Encode a message into self-contained packets, each at most ``max_payload_bytes`` long.

        Objects are packed greedily (all packets full but the last); an empty message gives one packet.

        Args:
            msg: the message.
            signer: the sender's credentials (with auth; None: this codec's HMAC keyring, if any).
            now: send time, seconds (the signature's generation time; None: ``msg.timestamp``).

        Raises:
            MessageError: ``non_finite`` / ``out_of_range`` naming the offending field and row, ``bad_fields``
                for inconsistent fields/queries, ``oversized`` if a record or the message cannot be packetized,
                ``unknown_sender`` if auth is on and there are no credentials for the sender.
        """
        if not isinstance(msg, RefPtsMessage):
            raise MessageError("bad_type", f"encode needs a RefPtsMessage, got {type(msg).__name__}")
        fields = msg.fields
        bits = int(fields) if isinstance(fields, int) else -1
        if bits & ~FLAG_FIELDS:  # not an int (-1), or bits beyond the fields'
            raise MessageError("bad_fields", f"msg.fields must combine Fields.VEL/SIZE/QUERY, got {fields!r}")
        objs = msg.objects
        if not isinstance(objs, ObjectSet):
            raise MessageError("bad_type", f"msg.objects must be an ObjectSet, got {type(objs).__name__}")
        n = objs.pos.shape[0]
        qdim = 0
        if bits & _QUERY_BIT:
            if objs.query is None or objs.query.shape[1] < 1:
                raise MessageError("bad_fields", "msg.fields has QUERY but msg.objects.query is missing or has D=0")
            qdim = int(objs.query.shape[1])
            if qdim > U16_MAX:
                raise MessageError("oversized", f"query dim {qdim} exceeds 65535")
        head = header_values(msg)
        plan = self._plans.get((bits, qdim))
        if plan is None:
            plan = self._encode_plan(bits, qdim)
        fmt, k, flags = plan
        if n <= k:
            n_packets = 1
        else:
            n_packets = -(-n // k)
            if n_packets > U16_MAX:
                raise MessageError("oversized", f"{n} objects need {n_packets} packets; at most 65535")
        if signer is not None or self._auth:
            signer = self._signer(signer, msg.sender_id)
        records = self._layout.encode_records(objs, _FIELDS_OF_BITS[bits], fmt)
        if n_packets == 1 and signer is None:  # the usual unsigned single packet, without _packetize's loop
            sender, seq, t_ms, x_cm, y_cm, yaw_code = head
            body = HEADER.pack(MAGIC, self._ver_layout, flags, sender, seq, 0, 1, n, qdim, t_ms, x_cm, y_cm, yaw_code)
            body += records
            return [body + zlib.crc32(body).to_bytes(4, "little")]
        t_send = float(msg.timestamp) if now is None else float(now)
        return self._packetize(records, fmt.bpo, n, k, n_packets, flags, qdim, head, signer, t_send)

    def _encode_plan(self, bits: int, qdim: int) -> tuple[RecordFormat, int, int]:
        """(record format, objects per packet, header flags) for messages of ``bits`` fields, cached.

        Raises:
            MessageError: ``oversized`` if one record does not fit in a packet (not cached).
        """
        fields = _FIELDS_OF_BITS[bits]
        fmt = self._own_format(fields, qdim)
        k = self.objects_per_packet(fields, qdim)
        if k < 1:
            raise MessageError(
                "oversized",
                f"one object ({fmt.bpo} B) does not fit in max_payload_bytes={self.cfg.max_payload_bytes} "
                f"with {HEADER_BYTES + self._trailer_max} B of header and trailer",
            )
        plan = (fmt, k, bits | (FLAG_QF32 if fmt.q_dtype == "<f4" else 0) | self._flag)
        self._plans.put((bits, qdim), plan)
        return plan

    def _signer(self, signer: PacketSigner | None, sender: int) -> PacketSigner | None:
        """The credentials that sign packets of ``sender`` (None without auth)."""
        if not self.cfg.auth:
            if signer is not None:
                raise MessageError("bad_fields", "signing credentials given but this codec has auth off")
            return None
        signer = self._keyring if signer is None else signer
        if signer is None:
            raise MessageError("unknown_sender", f"auth is on and there are no credentials for sender {sender}")
        if signer.flag != self._flag:
            raise MessageError(
                "bad_fields", f"credentials of the wrong scheme for auth_scheme {self.cfg.auth_scheme!r}"
            )
        return signer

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
        signer: PacketSigner | None,
        now: float,
    ) -> list[bytes]:
        """Split packed records into packets of at most ``k`` records: header + records + CRC [+ trailer]."""
        ver_layout = self._ver_layout
        sender, seq, t_ms, x_cm, y_cm, yaw_code = head
        packets: list[bytes] = []
        for i in range(n_packets):
            lo, hi = i * k, min(n, (i + 1) * k)
            head_b = HEADER.pack(
                MAGIC, ver_layout, flags, sender, seq, i, n_packets, hi - lo, qdim, t_ms, x_cm, y_cm, yaw_code
            )
            recs = records if n_packets == 1 else records[lo * bpo : hi * bpo]
            crc = zlib.crc32(recs, zlib.crc32(head_b))  # the CRC32 of header + records, without joining them first
            body = b"".join((head_b, recs, crc.to_bytes(4, "little")))
            if signer is not None:
                body += signer.seal(body, sender, now)
            packets.append(body)
        return packets

    # ---------------------------------------------------------------- decode

    def check_packet(
        self, packet: bytes, verifier: PacketVerifier | None = None, now: float | None = None
    ) -> PacketHeader:
        """Check everything about a packet except its object values: structure, length, CRC, fragment, trailer.

        The first of the two decoding steps (then :meth:`decode_checked`). The security trailer is verified
        last, so malformed packets cost no signature check.

        Args:
            packet: the bytes received.
            verifier: the receiver's credentials (with auth; None: this codec's HMAC keyring, if any).
            now: the receiver's clock, seconds (certificate validity, signature generation time).

        Raises:
            MessageError: see :data:`REASONS`.
        """
        if type(packet) is not bytes:
            if isinstance(packet, (bytearray, memoryview)):
                try:
                    packet = bytes(packet)
                except (TypeError, ValueError, BufferError) as e:  # e.g. a non-contiguous memoryview
                    raise MessageError("bad_type", f"packet buffer unusable: {e}") from None
            if not isinstance(packet, bytes):
                raise MessageError("bad_type", f"packet must be bytes, got {type(packet).__name__}")
        size = len(packet)
        if size < _MIN_PACKET:
            raise MessageError("truncated", f"{size} B is shorter than header + CRC ({HEADER_BYTES + CRC_BYTES} B)")
        if size > self._max_bytes:
            raise MessageError("oversized", f"{size} B exceeds max_payload_bytes={self.cfg.max_payload_bytes}")
        (magic, ver_layout, flags, sender, seq, frag_i, frag_n, n, qdim, t_ms, x_cm, y_cm, yaw_code) = (
            HEADER.unpack_from(packet)
        )
        if magic != MAGIC:
            raise MessageError("bad_magic", f"magic {magic!r} != {MAGIC!r}")
        combo_key = (ver_layout, flags, qdim)
        combo = self._combos.get(combo_key)
        cached = combo is not None
        if combo is None:
            combo = self._header_format(ver_layout, flags, qdim, sender)
        layout, fmt = combo
        body_end = HEADER_BYTES + n * fmt.bpo
        crc_end = body_end + CRC_BYTES
        expected = crc_end + self._trailer_length(packet, crc_end) if self._auth else crc_end
        if size != expected:
            if size < expected:
                raise MessageError("truncated", f"{size} B < {expected} B implied by {n} objects of {fmt.bpo} B")
            raise MessageError("bad_length", f"{size} B > {expected} B implied by {n} objects of {fmt.bpo} B")
        # CRC of header + records + their CRC field: the residue iff the CRC field is right (no slicing).
        if zlib.crc32(packet if size == crc_end else memoryview(packet)[:crc_end]) != _CRC_RESIDUE:
            raise MessageError("checksum", "CRC32 mismatch")
        if not cached:  # only packets that passed length and CRC enter the (bounded) cache
            self._combos.put(combo_key, combo)
        if sender > MAX_SENDER_ID:
            raise MessageError("out_of_range", f"sender id {sender} > {MAX_SENDER_ID}")
        if frag_n < 1 or frag_i >= frag_n:
            raise MessageError("out_of_range", f"fragment index {frag_i} not in [0, count={frag_n})")
        if self._auth:
            verifier = self._keyring if verifier is None else verifier
            if verifier is None:
                raise MessageError("unknown_sender", f"no credentials to verify sender {sender}")
            verifier.verify(packet, crc_end, sender, now)
        # tuple.__new__ is what PacketHeader(...) calls, without the NamedTuple's Python-level __new__ frame.
        return _new_tuple(
            PacketHeader,
            (packet, layout, fmt, flags & FLAG_FIELDS, sender, seq, frag_i, frag_n, n, t_ms, x_cm, y_cm, yaw_code),
        )

    def _trailer_length(self, packet: bytes, start: int) -> int:
        """Length of the security trailer that starts at ``packet[start]`` (0 without auth)."""
        if not self.cfg.auth:
            return 0
        if self.cfg.auth_scheme == "hmac":
            return self.cfg.tag_bytes
        return signing.trailer_length(packet, start)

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
        secured = flags & (FLAG_AUTH | FLAG_SIGNED)
        if secured & ~self._flag:
            raise MessageError(
                "bad_fields", f"packet carries a security trailer this codec does not use (flags=0x{flags:02x})"
            )
        if self.cfg.auth and not secured:
            raise MessageError("auth_missing", f"packet from sender {sender} carries no {self.cfg.auth_scheme} trailer")
        fmt = layout.record_format(flags & FLAG_FIELDS, qdim, q_dtype)  # not cached here: see check_packet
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
        if type(headers) is list and len(headers) == 1 and type(headers[0]) is PacketHeader:  # the usual case
            return self._decode_one(headers[0])
        h0, buf, base, n = self._gather(headers)
        _, layout, fmt, fields, sender, seq, _, _, _, t_ms, x_cm, y_cm, yaw_code = h0
        objects = layout.decode_records(buf, base, fmt, n, sender)
        pose = wire_pose(x_cm, y_cm, yaw_code)
        return RefPtsMessage(sender, seq, t_ms / 1000.0, pose, _FIELDS_OF_BITS[fields], objects)

    @staticmethod
    def _decode_one(header: PacketHeader) -> RefPtsMessage:
        """:meth:`decode_checked` of the one packet ``header`` (a :class:`PacketHeader` of :meth:`check_packet`)."""
        buf, layout, fmt, fields, sender, seq, _, _, n, t_ms, x_cm, y_cm, yaw_code = header
        objects = layout.decode_records(buf, HEADER_BYTES, fmt, n, sender)
        pose = wire_pose(x_cm, y_cm, yaw_code)
        return RefPtsMessage(sender, seq, t_ms / 1000.0, pose, _FIELDS_OF_BITS[fields], objects)

    @staticmethod
    def _gather(headers: Sequence[PacketHeader]) -> tuple[PacketHeader, bytes, int, int]:
        """(first header, records buffer, offset of the first record, object count) of checked packets.

        Raises:
            MessageError: see :meth:`decode_checked`.
        """
        if not isinstance(headers, (list, tuple)) or not all(isinstance(h, PacketHeader) for h in headers):
            raise MessageError("bad_type", f"decode_checked needs a list of PacketHeader, got {type(headers).__name__}")
        if not headers:
            raise MessageError("inconsistent", "no packets to decode")
        h0 = headers[0]
        if len(headers) == 1:
            return h0, h0.packet, HEADER_BYTES, h0.n_objects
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
        return h0, buf, 0, sum(h.n_objects for h in headers)
