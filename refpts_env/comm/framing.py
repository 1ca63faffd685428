"""Packet framing of the reference-point wire format: the 32-byte header, its flags, and the errors.

Packet = header (32 B) + ``n`` object records + CRC32 (4 B) [+ security trailer: an HMAC tag of
``tag_bytes``, or an ECDSA P-256 signature trailer (:mod:`refpts_env.comm.signing`)]. All integers
are little-endian. The records' layout is a :class:`~refpts_env.comm.layouts.RecordLayout`'s business;
the codec (:mod:`refpts_env.comm.codec`) puts the pieces together.

Header, 32 bytes (``struct`` format ``<2sBBHIHHHHIiiH``):

====== ==== ========================================================================
offset size field
====== ==== ========================================================================
0      2    magic ``b"RP"``
2      1    version (high nibble, = 1) | layout code (low nibble: 0 paper, 1 compact)
3      1    flags: bit0 VEL, bit1 SIZE, bit2 QUERY, bit3 queries are float32,
            bit6 ECDSA signature trailer present, bit7 HMAC tag present; bits 4-5 reserved (0)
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

The pose's z is not carried (decoded as 0). The CRC32 (``zlib.crc32``) covers header and records; the
optional security trailer (truncated HMAC-SHA256 tag, or signer + generation time + ECDSA signature)
covers everything before it.
"""

from __future__ import annotations

import math
import struct
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from refpts_env.comm.message import MessageError, RefPtsMessage
from refpts_env.types import Pose

if TYPE_CHECKING:
    from refpts_env.comm.layouts import RecordFormat, RecordLayout

MAGIC = b"RP"
VERSION = 1

HEADER = struct.Struct("<2sBBHIHHHHIiiH")
#: Header bytes per packet (without CRC and tag).
HEADER_BYTES = HEADER.size
CRC_BYTES = 4

FLAG_FIELDS = 0x07  # the Fields bits
FLAG_QF32 = 0x08
FLAG_SIGNED = 0x40  # ECDSA signature trailer (comm/signing.py)
FLAG_AUTH = 0x80  # HMAC tag (comm/auth.py)
FLAG_RESERVED = 0x30

U16_MAX = 0xFFFF
U32_MAX = 0xFFFFFFFF
I32_MAX = 0x7FFFFFFF
#: Largest sender id (decoded objects carry it in the int16 ``ObjectSet.source``).
MAX_SENDER_ID = 0x7FFF
#: Radians per unit of the header's pose yaw code.
POSE_YAW_UNIT = 2.0 * math.pi / 65536.0
_TWO_PI = 2.0 * math.pi
_new_object = object.__new__
_isfinite = math.isfinite


class PacketHeader(NamedTuple):
    """A packet that passed :meth:`Codec.check_packet` (structure, length, tag, CRC), with its header values.

    Attributes:
        packet: the packet's bytes.
        layout: the record layout named by its layout code.
        record: the byte layout of its object records.
        fields: the ``Fields`` bits of its flags.
        sender_id, seq, frag_index, frag_count, n_objects: header integers.
        t_ms, x_cm, y_cm, yaw_code: the sender's time and pose, in wire units.
    """

    packet: bytes
    layout: RecordLayout
    record: RecordFormat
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

    def sender_pose(self) -> Pose:
        """The sender's pose in SI units (yaw wrapped to (-pi, pi], z = 0)."""
        return wire_pose(self.x_cm, self.y_cm, self.yaw_code)


def wire_pose(x_cm: int, y_cm: int, yaw_code: int) -> Pose:
    """The pose of header values ``x_cm``, ``y_cm``, ``yaw_code`` in SI units (yaw wrapped to (-pi, pi], z = 0)."""
    # wrap_angle of a scalar is pi - np.mod(pi - a, 2 pi); Python's float % is the same remainder
    # (fmod, then the divisor's sign), bit for bit, without numpy's scalar overhead.
    yaw = yaw_code * POSE_YAW_UNIT
    # Pose(x, y, yaw)'s instance state (z = 0.0 by default) without the frozen dataclass's four setattr calls.
    pose = _new_object(Pose)
    d = pose.__dict__
    d["x"] = x_cm * 0.01
    d["y"] = y_cm * 0.01
    d["yaw"] = math.pi - ((math.pi - yaw) % _TWO_PI)
    d["z"] = 0.0
    return pose


def is_int(v: object) -> bool:
    """True for a Python or numpy integer that is not a bool."""
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def _is_number(v: object) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float, np.floating, np.integer)) and math.isfinite(v)


def header_values(msg: RefPtsMessage) -> tuple[int, int, int, int, int, int]:
    """Validate a message's header fields; return (sender, seq, t_ms, x_cm, y_cm, yaw_code) in wire units.

    Raises:
        MessageError: ``out_of_range``, ``non_finite`` or ``bad_type`` naming the field.
    """
    sender, seq, t, p = msg.sender_id, msg.seq, msg.timestamp, msg.sender_pose
    # Fast path for the usual exact types (Python int ids, float time and pose) and in-range values: the same
    # arithmetic as the checked path below, which handles (and names) everything else.
    if type(sender) is int and type(seq) is int and type(t) is float and type(p) is Pose:
        x, y, yaw = p.x, p.y, p.yaw
        if type(x) is float and type(y) is float and type(yaw) is float and 0 <= sender <= MAX_SENDER_ID and seq >= 0:
            tf, xf, yf = t * 1000.0, x * 100.0, y * 100.0
            # NaN/inf (given, or from a product that overflowed) makes the sum NaN/inf; so may a sum of finite
            # values: all take the checked path, which names the field.
            if _isfinite(tf + xf + yf + yaw):
                t_ms, x_cm, y_cm = round(tf), round(xf), round(yf)
                if 0 <= t_ms <= U32_MAX and -I32_MAX <= x_cm <= I32_MAX and -I32_MAX <= y_cm <= I32_MAX:
                    yaw_code = round((yaw % _TWO_PI) / POSE_YAW_UNIT) & U16_MAX  # _TWO_PI is 2.0 * math.pi
                    return sender, seq & U32_MAX, t_ms, x_cm, y_cm, yaw_code
    return _checked_header_values(msg)


def _checked_header_values(msg: RefPtsMessage) -> tuple[int, int, int, int, int, int]:
    """:func:`header_values` for any input: every check, each with its own error."""
    if not is_int(msg.sender_id) or not 0 <= msg.sender_id <= MAX_SENDER_ID:
        raise MessageError("out_of_range", f"msg.sender_id must be an integer in [0, 32767], got {msg.sender_id!r}")
    if not is_int(msg.seq) or msg.seq < 0:
        raise MessageError("out_of_range", f"msg.seq must be a non-negative integer, got {msg.seq!r}")
    seq = int(msg.seq) & U32_MAX  # sequence numbers wrap at 2**32
    t = msg.timestamp
    if not _is_number(t):
        raise MessageError("non_finite", f"msg.timestamp must be a finite number, got {t!r}")
    tf = float(t) * 1000.0  # (a huge time overflows to inf here: out of range, not an OverflowError below)
    t_ms = round(tf) if math.isfinite(tf) else -1
    if not 0 <= t_ms <= U32_MAX:
        raise MessageError("out_of_range", f"msg.timestamp must be in [0, 4294967.295] s, got {t!r}")
    p = msg.sender_pose
    if not isinstance(p, Pose):
        raise MessageError("bad_type", f"msg.sender_pose must be a Pose, got {type(p).__name__}")
    vals = []
    for name in ("x", "y", "yaw"):
        v = getattr(p, name)
        if not _is_number(v):
            raise MessageError("non_finite", f"msg.sender_pose.{name} must be a finite number, got {v!r}")
        vals.append(float(v))
    xf, yf = vals[0] * 100.0, vals[1] * 100.0
    x_cm, y_cm = (round(xf), round(yf)) if math.isfinite(xf + yf) else (I32_MAX + 1, 0)  # (overflow: out of range)
    if abs(x_cm) > I32_MAX or abs(y_cm) > I32_MAX:
        raise MessageError("out_of_range", f"msg.sender_pose x/y must be within +-21474836.47 m, got {vals[:2]}")
    yaw_code = round((vals[2] % (2.0 * math.pi)) / POSE_YAW_UNIT) & U16_MAX
    return int(msg.sender_id), seq, t_ms, x_cm, y_cm, yaw_code
