"""The reference-point message: what a sender shares in one frame, before encoding."""

from __future__ import annotations

import enum
from dataclasses import dataclass

from refpts_env.types import ObjectSet, Pose


class Fields(enum.IntFlag):
    """Optional per-object fields present in a message (positions, class and confidence always are)."""

    NONE = 0
    VEL = 1
    SIZE = 2  # length, width, height and yaw
    QUERY = 4

    def __or__(self, other: object) -> Fields:
        # enum.Flag.__or__ builds the result through the enum's call machinery (about 0.7 us, 0.2 here); the eight
        # combinations of the three bits are looked up instead: the same (cached) members, anything else
        # (other bits, other types) goes to Flag.__or__.
        if type(other) is Fields or type(other) is int:
            v = _int_or(self, other)
            if 0 <= v < 8:
                return _FIELDS_BY_VALUE[v]
        return enum.IntFlag.__or__(self, other)


_int_or = int.__or__  # the plain integer | of two ints (or Fields) without Flag's reflected __ror__
#: ``Fields(v)`` for each combination of the three bits (the members and the cached pseudo-members).
_FIELDS_BY_VALUE: tuple[Fields, ...] = tuple(Fields(v) for v in range(8))

#: The paper's sharing levels, by name.
LEVELS: dict[str, Fields] = {
    "pos": Fields.NONE,
    "pos_vel": Fields.VEL,
    "pos_size": Fields.SIZE,
    "pos_vel_size": Fields.VEL | Fields.SIZE,
}


@dataclass(frozen=True, eq=False)
class RefPtsMessage:
    """One sender's reference points for one frame.

    Attributes:
        sender_id: small integer id of the sending agent (its index in ``possible_agents``).
        seq: per-sender sequence number (wraps at 2**32).
        timestamp: simulation time at which the points were measured, seconds.
        sender_pose: the sender's pose *as the sender believes it* (noisy localization).
        fields: which optional fields are carried.
        objects: the reference points in the sender's local frame (x forward, y left).
            Fields not in ``fields`` are ignored by the encoder and zero after decoding.
    """

    sender_id: int
    seq: int
    timestamp: float
    sender_pose: Pose
    fields: Fields
    objects: ObjectSet

    def __init__(
        self, sender_id: int, seq: int, timestamp: float, sender_pose: Pose, fields: Fields, objects: ObjectSet
    ) -> None:
        # The generated frozen-dataclass __init__ sets each field through object.__setattr__ (one call per
        # field; a message is built per sender and frame): the same instance state, written into the
        # instance dict in field order (dataclass keeps an __init__ the class defines).
        d = self.__dict__
        d["sender_id"] = sender_id
        d["seq"] = seq
        d["timestamp"] = timestamp
        d["sender_pose"] = sender_pose
        d["fields"] = fields
        d["objects"] = objects


def decoded_message(
    sender_id: int, seq: int, timestamp: float, sender_pose: Pose, fields: Fields, objects: ObjectSet
) -> RefPtsMessage:
    """``RefPtsMessage(...)`` for the decoder's hot path (kept for callers; the constructor is as cheap now)."""
    return RefPtsMessage(sender_id, seq, timestamp, sender_pose, fields, objects)


#: Reasons a packet can be rejected (``MessageError.reason``).
REASONS: tuple[str, ...] = (
    "bad_type",  # not bytes-like
    "truncated",  # shorter than a header + CRC, or than its object count implies
    "oversized",  # longer than max_payload_bytes, or a message that cannot be packetized
    "bad_magic",
    "bad_version",
    "bad_layout",
    "bad_fields",  # unknown/reserved flag bits, query dim inconsistent with flags, a trailer the codec does not use
    "bad_length",  # longer than its object count implies
    "checksum",
    "non_finite",  # NaN/inf in a decoded or to-be-encoded value
    "out_of_range",  # value outside the layout's documented range, bad fragment index/count, bad class...
    "auth_missing",  # auth on, packet without the configured tag or signature
    "auth_failed",  # tag or signature does not verify
    "unknown_sender",  # no key for the sender, or (Receiver) the id of no agent in the scenario
    "inconsistent",  # packets decoded as one message do not belong together (Codec.decode_checked)
    "replay",  # (seq, fragment) already accepted or older than the replay window (Receiver only)
    "own_id",  # claims the receiving agent's own sender id (Receiver only)
    "stale",  # timestamp older than max_time_delta_s or ahead of the receiver's clock (Receiver only)
    "unknown_cert",  # signed with a certificate digest the receiver has not learnt yet (ECDSA)
    "bad_cert",  # certificate not issued by the trusted authority, expired, or for another sender (ECDSA)
)


class MessageError(ValueError):
    """A message cannot be encoded, or a packet was rejected.

    Attributes:
        reason: one of :data:`REASONS`.
    """

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
