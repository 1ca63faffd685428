"""Stateful packet intake of one receiving agent: strict decoding, authentication, anti-replay, rejection counts.

A :class:`Receiver` decodes through its codec's two-step path (:meth:`Codec.check_packet`, then
:meth:`Codec.decode_checked`) with a per-sender anti-replay window between the steps, so that only
packets that passed authentication move the window.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from refpts_env.comm.auth import ReplayWindow
from refpts_env.comm.framing import PacketHeader
from refpts_env.comm.message import REASONS, MessageError, RefPtsMessage
from refpts_env.types import ObjectSet

if TYPE_CHECKING:
    from refpts_env.comm.codec import Codec

__all__ = ["REASONS", "DecodedPacket", "MessageError", "Receiver", "merge_fragments"]


@dataclass(frozen=True, eq=False)
class DecodedPacket:
    """One decoded packet: its message (only this packet's objects) and its fragment position."""

    message: RefPtsMessage
    frag_index: int
    frag_count: int


class Receiver:
    """One receiving agent's packet intake (stateful; one per receiving agent).

    Every packet goes through :meth:`Codec.check_packet` (structure, length, tag,
    CRC), then, if ``replay_window > 0``, a per-sender anti-replay window over
    (seq, fragment) (only packets that passed authentication move it), then the
    value checks of :meth:`Codec.decode_checked`. Outcomes are counted per packet in
    :attr:`counts`: ``"accepted"`` plus one key per rejection reason in :data:`REASONS`
    (all present from the start, at 0).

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
