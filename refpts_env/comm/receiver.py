"""Stateful packet receiver (strict decoding, authentication, anti-replay, rejection counts).

:class:`Receiver` lives in :mod:`refpts_env.comm.codec` (it shares the codec's packet checks); this module
re-exports it so both import paths work.
"""

from __future__ import annotations

from refpts_env.comm.codec import REASONS, DecodedPacket, MessageError, Receiver

__all__ = ["REASONS", "DecodedPacket", "MessageError", "Receiver"]
