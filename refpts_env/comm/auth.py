"""Packet authentication: per-sender keys, truncated HMAC-SHA256 tags, an anti-replay window.

Each packet may carry a truncated HMAC-SHA256 tag over all its preceding bytes
(header, records and CRC32), keyed per sender. The receiver keeps, per sender, a
sliding window over sequence numbers (like IPsec's anti-replay window, RFC 4303
section 3.4.3) with the set of fragment indices already accepted for each
sequence number in the window; a packet whose (seq, fragment) was seen, or whose
seq has fallen behind the window, is a replay.
"""

from __future__ import annotations

import hashlib
import hmac
from collections.abc import Iterable

#: Length of keys made by :func:`derive_keys`.
KEY_BYTES = 32

_SEQ_MOD = 1 << 32
_SEQ_HALF = 1 << 31


def derive_keys(seed: int, sender_ids: Iterable[int], key_bytes: int = KEY_BYTES) -> dict[int, bytes]:
    """Deterministic per-sender keys from an episode seed (SHA-256 of a label, the seed and the id).

    Args:
        seed: non-negative integer seed (e.g. the env's reset seed).
        sender_ids: ids of the agents that need a key.
        key_bytes: key length, 16 to 32 bytes.

    Returns:
        A mapping ``sender_id -> key``; the same seed and ids give the same keys.

    Raises:
        ValueError: on a negative/non-integer seed or id, or a key length outside [16, 32].
    """
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if not 16 <= key_bytes <= 32:
        raise ValueError(f"key_bytes must be in [16, 32], got {key_bytes!r}")
    keys: dict[int, bytes] = {}
    for sid in sender_ids:
        if isinstance(sid, bool) or not isinstance(sid, int) or not 0 <= sid < 1 << 15:
            raise ValueError(f"sender id must be an integer in [0, 32767], got {sid!r}")
        material = b"refpts-env/v2v-key/" + seed.to_bytes(16, "little", signed=False) + sid.to_bytes(2, "little")
        keys[sid] = hashlib.sha256(material).digest()[:key_bytes]
    return keys


def compute_tag(key: bytes, data: bytes | memoryview, tag_bytes: int) -> bytes:
    """The first ``tag_bytes`` bytes of HMAC-SHA256(key, data)."""
    return hmac.new(key, data, hashlib.sha256).digest()[:tag_bytes]


def verify_tag(key: bytes, data: bytes | memoryview, tag: bytes | memoryview, tag_bytes: int) -> bool:
    """Constant-time check of a truncated tag."""
    return hmac.compare_digest(compute_tag(key, data, tag_bytes), bytes(tag))


class ReplayWindow:
    """Per-sender anti-replay state over (seq, fragment) pairs.

    Sequence numbers are compared in serial-number arithmetic (RFC 1982), so the
    window survives the 2**32 wrap. The window spans the ``size`` most recent
    sequence numbers ending at the highest one seen; within it, each fragment
    index of each sequence number is accepted once.
    """

    def __init__(self, size: int) -> None:
        """Args: size: window length in sequence numbers (>= 1)."""
        if size < 1:
            raise ValueError(f"replay window size must be >= 1, got {size!r}")
        self.size = int(size)
        self._top: dict[int, int] = {}
        self._seen: dict[int, dict[int, set[int]]] = {}

    def check_and_update(self, sender: int, seq: int, frag: int) -> bool:
        """Record (sender, seq, frag); return False if it is a replay or too old, True if fresh.

        Call it only for packets that passed authentication, so forged packets
        cannot move the window.
        """
        top = self._top.get(sender)
        if top is None:
            self._top[sender] = seq
            self._seen[sender] = {seq: {frag}}
            return True
        seen = self._seen[sender]
        ahead = (seq - top) % _SEQ_MOD
        if ahead != 0 and ahead < _SEQ_HALF:  # newer than anything seen: slide the window forward
            self._top[sender] = seq
            for s in [s for s in seen if (seq - s) % _SEQ_MOD >= self.size]:
                del seen[s]
            seen[seq] = {frag}
            return True
        behind = (top - seq) % _SEQ_MOD
        if behind >= self.size:
            return False
        frags = seen.setdefault(seq, set())
        if frag in frags:
            return False
        frags.add(frag)
        return True
