"""Packet authentication: the signer/verifier interfaces, HMAC group keys, and the anti-replay window.

A secured packet carries a trailer after its CRC32 that covers every byte before it. Two schemes:

* ``"hmac"`` (:class:`HmacAuth`, this module): a truncated HMAC-SHA256 tag under a symmetric key. With
  one group key (what :func:`~refpts_env.comm.security.build_credentials` gives every agent) it proves
  that a packet comes from *some* key holder and was not altered: channel integrity, not sender
  authentication, since any holder can sign as anyone.
* ``"ecdsa"`` (:mod:`refpts_env.comm.signing`): an ECDSA P-256 signature per packet by the sender's own
  private key, as IEEE 1609.2 / ETSI TS 103 097 do; receivers hold only the authority's public key and
  the certificates they learn. An agent cannot sign as another.

The receiver keeps, per sender, a sliding window over sequence numbers (IPsec's anti-replay window, RFC
4303 section 3.4.3) with the fragment indices already accepted for each sequence number in it; a packet
whose (seq, fragment) was seen, or whose seq has fallen behind the window, is a replay. Packets only move
the window after they passed authentication (when it is on).
"""

from __future__ import annotations

import hashlib
import hmac
from abc import ABC, abstractmethod
from collections.abc import Mapping

from refpts_env.comm.framing import FLAG_AUTH, MAX_SENDER_ID, is_int
from refpts_env.comm.keys import check_key
from refpts_env.comm.message import MessageError
from refpts_env.config import ConfigError

_SEQ_MOD = 1 << 32
_SEQ_HALF = 1 << 31


class PacketSigner(ABC):
    """A sender's signing credentials: turns a packet body into its security trailer."""

    #: The header flag announcing this signer's trailer.
    flag: int

    @abstractmethod
    def seal(self, body: bytes, sender: int, now: float) -> bytes:
        """The trailer for ``body`` (header + records + CRC32) sent by ``sender`` at time ``now`` (s).

        Raises:
            MessageError: ``unknown_sender`` if these credentials cannot sign for ``sender``.
        """


class PacketVerifier(ABC):
    """A receiver's verification credentials (stateful for certificate caches)."""

    #: The header flag of the trailers it verifies.
    flag: int

    @abstractmethod
    def verify(self, packet: bytes, start: int, sender: int, now: float | None) -> None:
        """Check the trailer at ``packet[start:]`` over ``packet[:start]`` for ``sender``.

        Raises:
            MessageError: ``auth_failed``, ``unknown_sender``, ``unknown_cert``, ``bad_cert`` or ``stale``.
        """


def compute_tag(key: bytes, data: bytes | memoryview, tag_bytes: int) -> bytes:
    """The first ``tag_bytes`` bytes of HMAC-SHA256(key, data)."""
    return hmac.new(key, data, hashlib.sha256).digest()[:tag_bytes]


def verify_tag(key: bytes, data: bytes | memoryview, tag: bytes | memoryview, tag_bytes: int) -> bool:
    """Constant-time check of a truncated tag."""
    return hmac.compare_digest(compute_tag(key, data, tag_bytes), bytes(tag))


class HmacAuth(PacketSigner, PacketVerifier):
    """Symmetric HMAC-SHA256 tags: a group key (every sender), or a key per sender id.

    It both signs and verifies: whoever can check a tag can make one (the nature of symmetric keys).

    Args:
        keys: one group key (bytes), or ``sender_id -> key``; every key at least 16 bytes.
        tag_bytes: tag length, 4 to 32.

    Raises:
        ConfigError: on a short or non-bytes key, a bad sender id or tag length.
    """

    flag = FLAG_AUTH

    def __init__(self, keys: bytes | Mapping[int, bytes], tag_bytes: int) -> None:
        if not is_int(tag_bytes) or not 4 <= tag_bytes <= 32:
            raise ConfigError(f"tag_bytes must be an integer in [4, 32], got {tag_bytes!r}")
        self.tag_bytes = int(tag_bytes)
        self._group: bytes | None = None
        self._keys: dict[int, bytes] = {}
        if isinstance(keys, Mapping):
            for sid, key in keys.items():
                if not is_int(sid) or not 0 <= int(sid) <= MAX_SENDER_ID:
                    raise ConfigError(f"keys: sender id must be an integer in [0, 32767], got {sid!r}")
                self._keys[int(sid)] = check_key(key, f"keys[{sid}]")
            if not self._keys:
                raise ConfigError("keys: at least one key is needed")
        else:
            self._group = check_key(keys, "group key")

    def _key(self, sender: int) -> bytes:
        key = self._group if self._group is not None else self._keys.get(sender)
        if key is None:
            raise MessageError("unknown_sender", f"no HMAC key for sender {sender}")
        return key

    def seal(self, body: bytes, sender: int, now: float) -> bytes:
        return compute_tag(self._key(sender), body, self.tag_bytes)

    def verify(self, packet: bytes, start: int, sender: int, now: float | None) -> None:
        if not verify_tag(self._key(sender), packet[:start], packet[start:], self.tag_bytes):
            raise MessageError("auth_failed", f"tag does not verify for sender {sender}")


class ReplayWindow:
    """Per-sender anti-replay state over (seq, fragment) pairs.

    Sequence numbers are compared in serial-number arithmetic (RFC 1982), so the window survives the
    2**32 wrap. The window spans the ``size`` most recent sequence numbers ending at the highest one
    seen; within it, each fragment index of each sequence number is accepted once.

    A packet from far ahead (up to 2**31 - 1) slides the window there. So that one such packet (forged,
    where authentication is off) cannot lock a sender out, a packet that has fallen behind the window
    but carries a timestamp newer than anything accepted from its sender re-anchors the window on
    itself: a replay always carries an old timestamp, and the sender's next frame a new one. After a
    re-anchoring, packets no newer than the newest timestamp seen before it are replays (the jump threw
    away the record of which sequence numbers were seen).

    Memory is bounded: fragment indices are kept as bit masks (at most 8 KiB per sequence number), and at
    most ``max_senders`` senders are tracked (the oldest is forgotten first).

    Args:
        size: window length in sequence numbers (>= 1).
        max_senders: most senders tracked at once (>= 1).
    """

    def __init__(self, size: int, max_senders: int = 1024) -> None:
        if size < 1:
            raise ValueError(f"replay window size must be >= 1, got {size!r}")
        if max_senders < 1:
            raise ValueError(f"max_senders must be >= 1, got {max_senders!r}")
        self.size = int(size)
        self.max_senders = int(max_senders)
        self._top: dict[int, int] = {}
        self._newest_t: dict[int, int] = {}
        self._floor_t: dict[int, int] = {}
        self._seen: dict[int, dict[int, int]] = {}

    def _anchor(self, sender: int, seq: int, frag: int, t_ms: int | None) -> None:
        if sender not in self._top and len(self._top) >= self.max_senders:
            oldest = next(iter(self._top))
            for d in (self._top, self._seen, self._newest_t, self._floor_t):
                d.pop(oldest, None)
        self._top[sender] = seq
        self._seen[sender] = {seq: 1 << frag}
        if t_ms is not None:
            self._newest_t[sender] = max(t_ms, self._newest_t.get(sender, t_ms))

    def check_and_update(self, sender: int, seq: int, frag: int, t_ms: int | None = None) -> bool:
        """Record (sender, seq, frag); return False if it is a replay or too old, True if fresh.

        Call it only for packets that passed authentication, so forged packets cannot move the window.

        Args:
            sender, seq, frag: the packet's header values.
            t_ms: its timestamp (ms); None disables the re-anchoring described above.
        """
        top = self._top.get(sender)
        if top is None:
            self._anchor(sender, seq, frag, t_ms)
            return True
        floor = self._floor_t.get(sender)
        if floor is not None and t_ms is not None and t_ms <= floor:
            return False
        seen = self._seen[sender]
        ahead = (seq - top) % _SEQ_MOD
        if ahead != 0 and ahead < _SEQ_HALF:  # newer than anything seen: slide the window forward
            self._top[sender] = seq
            size = self.size
            # Every entry lies ``b`` in [0, size) behind the old top (the window holds nothing else), so it
            # is (a + b) behind the new one, no wrap: sliding forward drops exactly the entries with
            # b >= size - ahead. Pop those few positions rather than scan the whole window.
            if ahead == 1:  # the usual next message: the one position b = size - 1 drops out
                seen.pop((top - size + 1) % _SEQ_MOD, None)
            elif ahead >= size:
                seen.clear()
            elif ahead < len(seen):
                for b in range(size - ahead, size):
                    seen.pop((top - b) % _SEQ_MOD, None)
            else:
                for s in [s for s in seen if (seq - s) % _SEQ_MOD >= size]:
                    del seen[s]
            seen[seq] = 1 << frag
            # _note_time, inline on this once-per-packet path
            if t_ms is not None and t_ms > self._newest_t.get(sender, -1):
                self._newest_t[sender] = t_ms
            return True
        behind = (top - seq) % _SEQ_MOD
        if behind >= self.size:
            newest = self._newest_t.get(sender)
            if t_ms is not None and newest is not None and t_ms > newest:
                self._anchor(sender, seq, frag, t_ms)  # the window was moved by a bogus jump
                self._floor_t[sender] = newest
                return True
            return False
        mask = seen.get(seq, 0)
        bit = 1 << frag
        if mask & bit:
            return False
        seen[seq] = mask | bit
        self._note_time(sender, t_ms)
        return True

    def _note_time(self, sender: int, t_ms: int | None) -> None:
        if t_ms is not None and t_ms > self._newest_t.get(sender, -1):
            self._newest_t[sender] = t_ms

    @property
    def n_senders(self) -> int:
        """Senders currently tracked."""
        return len(self._top)


__all__ = ["HmacAuth", "PacketSigner", "PacketVerifier", "ReplayWindow", "compute_tag", "verify_tag"]
