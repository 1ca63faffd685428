"""Stateful packet intake of one receiving agent: strict decoding, authentication, freshness, anti-replay,
rejection counts.

A :class:`Receiver` decodes through its codec's two-step path (:meth:`Codec.check_packet`, then
:meth:`Codec.decode_checked`) with, between the steps, the checks that need the receiver's own state: who
it is and which senders exist, its clock (timestamp freshness) and a per-sender anti-replay window, so that
only packets that passed authentication move the window.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from refpts_env.comm.auth import PacketVerifier, ReplayWindow
from refpts_env.comm.framing import MAX_SENDER_ID, PacketHeader, is_int
from refpts_env.comm.message import REASONS, MessageError, RefPtsMessage
from refpts_env.config import ConfigError
from refpts_env.types import ObjectSet

if TYPE_CHECKING:
    from refpts_env.comm.codec import Codec

__all__ = ["REASONS", "DecodeCache", "DecodedPacket", "MessageError", "Receiver", "merge_fragments"]


@dataclass(frozen=True, eq=False)
class DecodedPacket:
    """One decoded packet: its message (only this packet's objects) and its fragment position."""

    message: RefPtsMessage
    frag_index: int
    frag_count: int


class DecodeCache:
    """Decoded messages by their packets' bytes, shared by the receivers of one channel (one codec).

    A broadcast reaches every receiver with the same bytes, and decoding the object values of checked
    packets is a pure function of those bytes (for one codec): each message is then decoded once, not
    once per receiver. Every receiver still checks every packet itself (structure, CRC, its own
    verifier, sender, freshness, replay window) and counts every outcome; only the value decoding is
    shared. Decode errors are not cached (each receiver meets and counts them). The decoded arrays are
    shared by the receivers, so they are made read-only.

    Args:
        max_entries: messages kept (oldest dropped first); a frame needs one per sender and message.
    """

    def __init__(self, max_entries: int = 1024) -> None:
        if max_entries < 1:
            raise ValueError(f"max_entries must be >= 1, got {max_entries}")
        self.max_entries = int(max_entries)
        self._codec: Codec | None = None
        self._messages: dict[bytes | tuple[bytes, ...], RefPtsMessage] = {}

    def decode(self, codec: Codec, headers: Sequence[PacketHeader]) -> RefPtsMessage:
        """``codec.decode_checked(headers)``, from the cache when these packets were decoded before.

        Raises:
            MessageError: as :meth:`Codec.decode_checked`.
            ValueError: a cache used with two codecs.
        """
        if self._codec is None:
            self._codec = codec
        elif codec is not self._codec:
            raise ValueError("a DecodeCache serves the receivers of one codec")
        key = headers[0].packet if len(headers) == 1 else tuple(h.packet for h in headers)
        msg = self._messages.get(key)
        if msg is None:
            msg = codec.decode_checked(headers)
            for arr in vars(msg.objects).values():
                if arr is not None:
                    arr.flags.writeable = False
            if len(self._messages) >= self.max_entries:
                del self._messages[next(iter(self._messages))]
            self._messages[key] = msg
        return msg

    def clear(self) -> None:
        """Forget every decoded message."""
        self._messages.clear()


class Receiver:
    """One receiving agent's packet intake (stateful; one per receiving agent).

    Every packet goes through :meth:`Codec.check_packet` (structure, length, CRC, then the security
    trailer with ``verifier``), then the receiver's own checks: a sender id that is its own (``own_id``)
    or names no agent (not in ``senders``) is rejected; with a clock (``now``), a timestamp older than
    ``max_time_delta_s`` or ahead by more than ``max_future_s`` is ``stale``; then, if
    ``replay_window > 0``, a per-sender anti-replay window over (seq, fragment); then the value checks of
    :meth:`Codec.decode_checked`. Outcomes are counted per packet in :attr:`counts`: ``"accepted"`` plus
    one key per rejection reason in :data:`REASONS` (all present from the start, at 0). Nothing a sender
    puts on the air raises: every bad input is a counted rejection.

    Args:
        codec: the codec to decode with.
        verifier: this receiver's credentials when auth is on (None: the codec's HMAC keyring, if any).
        own_id: this receiver's own sender id (packets claiming it are ``own_id``), or None.
        senders: the sender ids that exist (others are ``unknown_sender``), or None for any id.
        decode_cache: a :class:`DecodeCache` shared with the other receivers of the same codec (decode
            each broadcast message once), or None (decode every message here).
    """

    def __init__(
        self,
        codec: Codec,
        verifier: PacketVerifier | None = None,
        *,
        own_id: int | None = None,
        senders: Iterable[int] | None = None,
        decode_cache: DecodeCache | None = None,
    ) -> None:
        self.codec = codec
        self.decode_cache = decode_cache
        self.verifier = verifier
        if own_id is not None and (not is_int(own_id) or not 0 <= own_id <= MAX_SENDER_ID):
            raise ConfigError(f"own_id must be a sender id in [0, {MAX_SENDER_ID}], got {own_id!r}")
        self.own_id = None if own_id is None else int(own_id)
        self.senders = None if senders is None else frozenset(int(s) for s in senders)
        self.counts: dict[str, int] = {"accepted": 0, **dict.fromkeys(REASONS, 0)}
        cfg = codec.cfg
        n_max = 1024 if self.senders is None else max(1, len(self.senders))
        self._window = ReplayWindow(cfg.replay_window, n_max) if cfg.replay_window > 0 else None
        self._max_age_ms = cfg.max_time_delta_s * 1000.0 if cfg.max_time_delta_s > 0 else None
        self._max_ahead_ms = cfg.max_future_s * 1000.0
        self.last_error: MessageError | None = None

    def _reject(self, e: MessageError) -> None:
        self.counts[e.reason] = self.counts.get(e.reason, 0) + 1
        self.last_error = e

    def _check(self, packet: bytes, now: float | None) -> PacketHeader | None:
        try:
            hdr = self.codec.check_packet(packet, self.verifier, now)
            # _check_sender's tests inline; it runs (and raises the error of the first failed test) only on a failure.
            sid = hdr.sender_id
            bad = sid == self.own_id or (self.senders is not None and sid not in self.senders)
            if not bad and now is not None:
                age_ms = now * 1000.0 - hdr.t_ms
                bad = (self._max_age_ms is not None and age_ms > self._max_age_ms) or -age_ms > self._max_ahead_ms
            if bad:
                self._check_sender(hdr, now)
        except MessageError as e:
            self._reject(e)
            return None
        if self._window is not None and not self._window.check_and_update(sid, hdr.seq, hdr.frag_index, hdr.t_ms):
            self._reject(
                MessageError(
                    "replay", f"sender {hdr.sender_id} seq {hdr.seq} fragment {hdr.frag_index} already seen or too old"
                )
            )
            return None
        return hdr

    def _check_sender(self, hdr: PacketHeader, now: float | None) -> None:
        """Who the packet claims to be and when: own id, existing sender, timestamp freshness."""
        sid = hdr.sender_id
        if sid == self.own_id:
            raise MessageError("own_id", f"packet claims this receiver's own sender id {sid}")
        if self.senders is not None and sid not in self.senders:
            raise MessageError("unknown_sender", f"sender id {sid} names no agent")
        if now is not None:
            age_ms = now * 1000.0 - hdr.t_ms
            if (self._max_age_ms is not None and age_ms > self._max_age_ms) or -age_ms > self._max_ahead_ms:
                raise MessageError("stale", f"timestamp {hdr.t_ms / 1000:.3f} s is {age_ms / 1000:.3f} s before now")

    def accept_packet(self, packet: bytes, now: float | None = None) -> DecodedPacket | None:
        """Like :meth:`accept`, also returning the fragment index and count."""
        hdr = self._check(packet, now)
        if hdr is None:
            return None
        try:
            msg = self.codec.decode_checked([hdr])
        except MessageError as e:
            self._reject(e)
            return None
        self.counts["accepted"] += 1
        return DecodedPacket(msg, hdr.frag_index, hdr.frag_count)

    def accept(self, packet: bytes, now: float | None = None) -> RefPtsMessage | None:
        """Decode and check one packet; None (and a counted reason) when it is rejected.

        Args:
            packet: the received bytes.
            now: the receiver's clock, seconds (None: no freshness check).
        """
        dec = self.accept_packet(packet, now)
        return None if dec is None else dec.message

    def accept_many(self, packets: Sequence[bytes], now: float | None = None) -> list[RefPtsMessage]:
        """Accept a batch of packets (any senders, any order): one merged message per (sender, seq).

        Same checks and counts as calling :meth:`accept` on each packet, but the object values of all
        good packets of one message are decoded in one numpy pass. Messages come out in order of their
        first packet; objects in packet order. A batch that is not a sequence of packets (bytes-like
        itself, or not iterable) counts once as ``bad_type``.
        """
        if type(packets) is list and len(packets) == 1:  # the usual case: one message in one packet
            hdr = self._check(packets[0], now)
            if hdr is None:
                return []
            try:
                if self.decode_cache is None:
                    msg = self.codec._decode_one(hdr)  # decode_checked([hdr]) without its list checks
                else:
                    msg = self.decode_cache.decode(self.codec, [hdr])
            except MessageError as e:
                self._reject(e)
                return []
            self.counts["accepted"] += 1
            return [msg]
        if type(packets) is not list and (
            isinstance(packets, (bytes, bytearray, memoryview, str)) or not isinstance(packets, Iterable)
        ):  # (a list is a batch: the ABC check costs more than the rest of a small batch's bookkeeping)
            self._reject(
                MessageError("bad_type", f"accept_many needs a sequence of packets, got {type(packets).__name__}")
            )
            return []
        checked = [hdr for p in packets if (hdr := self._check(p, now)) is not None]
        if len(checked) <= 1:  # the usual case (one message, one packet): nothing to group
            groups: Iterable[list[PacketHeader]] = [checked] if checked else []
        else:
            by_key: dict[bytes, list[PacketHeader]] = {}
            for hdr in checked:
                by_key.setdefault(hdr.message_key, []).append(hdr)
            groups = by_key.values()
        out: list[RefPtsMessage] = []
        for hdrs in groups:
            try:
                out.append(self._decode(hdrs))
                self.counts["accepted"] += len(hdrs)
                continue
            except MessageError as e:
                if len(hdrs) == 1:  # that packet's values are bad: decoding it again would fail alike
                    self._reject(e)
                    continue
            good = []  # some packet's values are bad: find which, keep the others
            for h in hdrs:
                try:
                    good.append(self._decode([h]))
                    self.counts["accepted"] += 1
                except MessageError as e:
                    self._reject(e)
            if good:
                out.append(merge_fragments(good))
        return out

    def _decode(self, headers: list[PacketHeader]) -> RefPtsMessage:
        if self.decode_cache is None:
            return self.codec.decode_checked(headers)
        return self.decode_cache.decode(self.codec, headers)

    @property
    def rejected(self) -> int:
        """Total rejected packets, all reasons."""
        c = self.counts
        return sum(c.values()) - c.get("accepted", 0)  # (integer counts: the same total)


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
