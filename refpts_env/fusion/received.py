"""Received reference points, and the screening of one frame's messages down to one per sender."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from math import isfinite
from typing import NamedTuple

from refpts_env.comm.message import Fields, RefPtsMessage
from refpts_env.fusion.result import FusionStats
from refpts_env.types import ObjectSet, Pose


@dataclass(frozen=True, eq=False)
class ReceivedRefPts:
    """Reference points received from one sender (one decoded message or packet).

    Attributes:
        sender: the sender's agent index.
        sender_pose: the sender's pose as the sender believed it (message header).
        measured_at: simulation time the points were measured, seconds.
        fields: which optional fields the sender actually sent.
        objects: points in the sender's local frame; fields not sent are zero.
    """

    sender: int
    sender_pose: Pose
    measured_at: float
    fields: Fields
    objects: ObjectSet

    @classmethod
    def from_message(cls, msg: RefPtsMessage) -> ReceivedRefPts:
        """Wrap a decoded :class:`RefPtsMessage`."""
        return cls(msg.sender_id, msg.sender_pose, msg.timestamp, Fields(msg.fields), msg.objects)


class Message(NamedTuple):
    """One sender's message of this frame: its newest packets that agree on fields and pose, joined.

    (A named tuple: built per sender and frame, it costs a fraction of a frozen dataclass.)
    """

    sender: int
    measured_at: float
    fields: Fields
    pose: Pose
    objects: ObjectSet


def latest_messages(
    received: Sequence[ReceivedRefPts], ego_index: int, now: float, max_age_s: float, st: FusionStats
) -> list[Message]:
    """Each sender's usable message, senders in ascending order; counts what is dropped in ``st``.

    Entries with a non-finite pose or time, or from the future, are invalid; entries older than
    ``max_age_s`` are stale; of one sender's entries only the newest ``measured_at`` counts (the
    others are stale), and among those, packets disagreeing with the first on fields or pose are
    invalid.

    Raises:
        TypeError: an entry is not a :class:`ReceivedRefPts`.
        ValueError: an entry claims to come from the ego itself.
    """
    by_sender: dict[int, list[ReceivedRefPts]] = {}
    for r in received:
        if not isinstance(r, ReceivedRefPts) or not isinstance(r.objects, ObjectSet):
            raise TypeError(f"received entries must be ReceivedRefPts, got {type(r).__name__}")
        sender = int(r.sender)
        if sender == ego_index:
            raise ValueError(f"received points from sender {r.sender}, which is the ego itself")
        n, t = len(r.objects), r.measured_at  # (each read once: this runs per entry and receiver)
        st.n_received += n
        p = r.sender_pose
        pose_ok = isfinite(p.x) and isfinite(p.y) and isfinite(p.yaw) and isfinite(p.z)
        if not (pose_ok and isfinite(t) and t <= now + 1e-9):
            st.n_rejected_invalid += n
            continue
        if now - t > max_age_s:
            st.n_rejected_stale += n
            continue
        by_sender.setdefault(sender, []).append(r)
    return [_join(sender, by_sender[sender], st) for sender in sorted(by_sender)]


def _join(sender: int, entries: list[ReceivedRefPts], st: FusionStats) -> Message:
    """One sender's entries as one message (see :func:`latest_messages`)."""
    if len(entries) == 1:  # the usual case: one message, one packet
        e = entries[0]
        f = e.fields
        return Message(sender, e.measured_at, f if type(f) is Fields else Fields(f), e.sender_pose, e.objects)
    newest = max(e.measured_at for e in entries)
    parts = [e for e in entries if e.measured_at == newest]
    st.n_rejected_stale += sum(len(e.objects) for e in entries if e.measured_at != newest)
    # Packets of one message: fields and pose must agree, else treat them as the first packet's.
    fields_ = Fields(parts[0].fields)
    pose = parts[0].sender_pose
    key = (pose.x, pose.y, pose.yaw, pose.z)
    consistent = [
        p
        for p in parts
        if Fields(p.fields) == fields_ and (p.sender_pose.x, p.sender_pose.y, p.sender_pose.yaw, p.sender_pose.z) == key
    ]
    st.n_rejected_invalid += sum(len(p.objects) for p in parts if p not in consistent)
    obj = consistent[0].objects if len(consistent) == 1 else ObjectSet.concat([p.objects for p in consistent])
    return Message(sender, newest, fields_, pose, obj)
