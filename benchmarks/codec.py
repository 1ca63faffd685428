"""Codec speed and size benchmark: encode/decode of a 900-object message per layout and sharing level.

Run: ``python benchmarks/codec.py [--quick] [--n 900] [--repeat 200]``. Prints bytes (total, per object, packets)
and the median time per whole-message encode and decode (all packets, ``check_packet`` each then one
``decode_checked``), and per-packet decode (``check_packet`` + ``decode_checked`` per packet), without
authentication, with an HMAC group key (``+hmac``) and with ECDSA P-256 signatures (``+ecdsa``, when the
``cryptography`` package is installed; every packet verified, certificates cached). ``--quick``: 20 repeats.
The cost of security alone (per packet and per frame) is ``benchmarks/security.py``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from refpts_env.comm.auth import PacketSigner, PacketVerifier
from refpts_env.comm.codec import Codec, CodecConfig, PacketHeader
from refpts_env.comm.message import LEVELS, Fields, MessageError, RefPtsMessage
from refpts_env.comm.receiver import Receiver
from refpts_env.comm.security import build_credentials
from refpts_env.types import ObjectSet, Pose


def make_objects(rng: np.random.Generator, n: int, qdim: int) -> ObjectSet:
    """Random objects within the compact layout's ranges."""
    return ObjectSet(
        pos=rng.uniform(-150, 150, (n, 3)),
        vel=rng.uniform(-40, 40, (n, 2)),
        size=rng.uniform(0.5, 20, (n, 3)),
        yaw=rng.uniform(-np.pi, np.pi, n),
        score=rng.uniform(0, 1, n),
        cls=rng.integers(0, 7, n),
        query=rng.normal(size=(n, qdim)).astype(np.float32) if qdim else None,
    )


def median_time(fn: object, repeat: int) -> float:
    """Median wall time of ``fn()`` in seconds."""
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()  # type: ignore[operator]
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def decode_message(codec: Codec, packets: list[bytes], verifier: PacketVerifier | None = None) -> RefPtsMessage:
    """All packets of one message, decoded in one pass (the Receiver's path without its replay window).

    Raises:
        MessageError: on anything but a list of valid packets (``bad_type`` for a non-list).
    """
    if not isinstance(packets, (list, tuple)):
        raise MessageError("bad_type", f"packets must be a list of bytes, got {type(packets).__name__}")
    headers: list[PacketHeader] = [codec.check_packet(p, verifier) for p in packets]
    return codec.decode_checked(headers)


def decode_each(codec: Codec, packets: list[bytes], verifier: PacketVerifier | None = None) -> list[RefPtsMessage]:
    """Each packet decoded on its own."""
    return [codec.decode_checked([codec.check_packet(p, verifier)]) for p in packets]


def schemes() -> list[str]:
    """The security modes to measure: none, hmac, and ecdsa if ``cryptography`` is installed."""
    try:
        import cryptography  # noqa: F401
    except ImportError:
        return ["none", "hmac"]
    return ["none", "hmac", "ecdsa"]


def codec_and_credentials(layout: str, scheme: str) -> tuple[Codec, PacketSigner | None, PacketVerifier | None]:
    """A codec for ``scheme`` and a sender's (id 1) signer and a receiver's verifier."""
    cfg = CodecConfig(layout=layout, auth=scheme != "none", auth_scheme="hmac" if scheme == "none" else scheme)
    creds = build_credentials(cfg, 2)
    return Codec(cfg), creds[1].signer, creds[0].verifier


def main() -> None:
    """Print the size and speed table."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=900)
    ap.add_argument("--repeat", type=int, default=200)
    ap.add_argument("--qdim", type=int, default=256)
    ap.add_argument("--quick", action="store_true", help="20 repeats (overrides --repeat)")
    args = ap.parse_args()
    if args.quick:
        args.repeat = 20
    rng = np.random.default_rng(0)
    objs = make_objects(rng, args.n, args.qdim)
    levels = {**LEVELS, "pos_vel_size_query": Fields.VEL | Fields.SIZE | Fields.QUERY}
    print(f"{args.n} objects, queries D={args.qdim}; times are medians of {args.repeat} runs")
    hdr = f"{'layout':8} {'level':22} {'B/obj':>5} {'pkts':>4} {'bytes':>7} {'KiB':>6} {'enc us':>7}"
    print(hdr + f" {'dec_msg us':>10} {'dec/pkt us':>10} {'per-pkt decode: us/pkt':>22}")
    for layout in ("paper", "compact"):
        for scheme in schemes():
            for name, fields in levels.items():
                if scheme != "none" and fields & Fields.QUERY:
                    continue
                codec, signer, verifier = codec_and_credentials(layout, scheme)  # fresh: the first packet signs
                msg = RefPtsMessage(1, 0, 10.0, Pose(100.0, -50.0, 0.3), fields, objs)
                packets = codec.encode(msg, signer, now=10.0)  # (ECDSA: the first packet carries the certificate)
                total = sum(map(len, packets))
                extra = 108 if scheme == "ecdsa" else 0
                assert total == codec.message_bytes(args.n, fields, args.qdim) + extra
                reps = max(5, args.repeat // (10 if fields & Fields.QUERY else 1))
                t_enc = median_time(lambda c=codec, m=msg, s=signer: c.encode(m, s, now=10.0), reps)
                t_msg = median_time(lambda c=codec, p=packets, v=verifier: decode_message(c, p, v), reps)
                t_dec = median_time(lambda c=codec, p=packets, v=verifier: decode_each(c, p, v), reps)
                label = name + ("" if scheme == "none" else f"+{scheme}")
                print(
                    f"{layout:8} {label:22} {codec.bytes_per_object(fields, args.qdim):5d} {len(packets):4d} "
                    f"{total:7d} {total / 1024:6.1f} {t_enc * 1e6:7.1f} {t_msg * 1e6:10.1f} "
                    f"{t_msg / len(packets) * 1e6:10.1f} {t_dec / len(packets) * 1e6:22.1f}"
                )
    # Receiver path (decode + replay window) for the default compact pos_vel_size message.
    codec = Codec(CodecConfig())
    fields = LEVELS["pos_vel_size"]
    seqs = [codec.encode(RefPtsMessage(1, s, 0.2 * s, Pose(0.0, 0.0, 0.0), fields, objs)) for s in range(64)]

    def run_receiver() -> None:
        rx = Receiver(codec)
        for pk in seqs:
            for p in pk:
                rx.accept(p)

    def run_receiver_many() -> None:
        rx = Receiver(codec)
        for pk in seqs:
            rx.accept_many(pk)

    n_pk = sum(map(len, seqs))
    t = median_time(run_receiver, max(3, args.repeat // 20))
    print(f"Receiver.accept      (compact pos_vel_size, {n_pk} packets): {t / n_pk * 1e6:.1f} us/packet")
    t = median_time(run_receiver_many, max(3, args.repeat // 20))
    print(f"Receiver.accept_many (compact pos_vel_size, {n_pk} packets): {t / n_pk * 1e6:.1f} us/packet")


if __name__ == "__main__":
    main()
