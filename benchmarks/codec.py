"""Codec speed and size benchmark: encode/decode of a 900-object message per layout and sharing level.

Run: ``python benchmarks/codec.py [--quick] [--n 900] [--repeat 200]``. Prints bytes (total, per object, packets)
and the median time per whole-message encode and decode (all packets, ``check_packet`` each then one
``decode_checked``), and per-packet decode (``check_packet`` + ``decode_checked`` per packet), without
authentication, with an HMAC group key (``+hmac``) and with ECDSA P-256 signatures (``+ecdsa``, when the
``cryptography`` package is installed; every packet verified, certificates cached). ``--quick``: 20 repeats.
The cost of security alone (per packet and per frame) is ``benchmarks/security.py``.

``--round`` prints only issue 13's per-call figure, what ``scale.py``'s ``per_call`` times as
``encode_decode_20_us``: encode a 20-object compact position + velocity + size message and take it in
through a :class:`Receiver` (``accept_many``, clock and replay window on), best of ``--repeat`` means of 50
calls, in microseconds. ``--baseline PYTHON`` runs that figure alternately in this interpreter and in
``PYTHON`` (e.g. a venv with another commit installed: ``../other-venv/bin/python``), ``--rounds`` times each,
and prints the best of each and their ratio (A/B on a loaded machine). ``--numpy`` switches the compiled
record kernels off (the layouts' numpy path, as without numba: the same bytes, slower).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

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


def codec_round_us(repeat: int, inner: int = 50) -> float:
    """Microseconds per encode + ``Receiver.accept_many`` of a 20-object message (``scale.py``'s per-call figure).

    The objects are ``scale.py``'s (20 of ``fusion.py``'s synthetic detections, with velocity, size, yaw and
    score), the codec the full pipeline's default (compact layout, no auth), the pose a SUMO highway agent's.
    """
    from fusion import _scenes  # benchmarks/fusion.py
    from timing import best_mean_us

    own = _scenes(np.random.default_rng(0))[(1, 50)][0]
    objs = own.take(np.arange(20))
    codec = Codec(CodecConfig())
    rx = Receiver(codec, own_id=0, senders=range(4))
    pose = Pose(462.7, -5.25, 0.0, 0.8)
    seq = iter(range(1, 10**9))

    def codec_round() -> list[RefPtsMessage]:
        msg = RefPtsMessage(1, next(seq), 0.0, pose, Fields.VEL | Fields.SIZE, objs)
        return rx.accept_many(codec.encode(msg, now=0.0), now=0.0)

    assert len(codec_round()[0].objects) == 20
    return best_mean_us(codec_round, repeat, inner)


def ab_rounds(baseline: str, rounds: int, repeat: int) -> None:
    """Print the per-call figure of this interpreter and of ``baseline``, measured alternately."""
    cmd = [str(Path(__file__).resolve()), "--round", "--json", "--repeat", str(repeat)]
    best: dict[str, float] = {"this": float("inf"), "baseline": float("inf")}
    for _ in range(rounds):
        for name, python in (("this", sys.executable), ("baseline", baseline)):
            out = subprocess.run([python, *cmd], capture_output=True, text=True, check=True).stdout
            best[name] = min(best[name], json.loads(out.strip().splitlines()[-1])["encode_decode_20_us"])
    print(f"encode + decode of 20 objects: {best['this']:.1f} us ({sys.executable}), {best['baseline']:.1f} us "
          f"({baseline}): {best['baseline'] / best['this']:.2f}x; best of {rounds} alternating runs")  # fmt: skip


def main() -> None:
    """Print the size and speed table."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=900)
    ap.add_argument("--repeat", type=int, default=200)
    ap.add_argument("--qdim", type=int, default=256)
    ap.add_argument("--quick", action="store_true", help="20 repeats (overrides --repeat)")
    ap.add_argument("--round", action="store_true", help="only the per-call encode + decode figure (scale.py's)")
    ap.add_argument("--json", action="store_true", help="with --round: print it as JSON")
    ap.add_argument("--baseline", metavar="PYTHON", help="with --round: A/B against this interpreter")
    ap.add_argument("--rounds", type=int, default=5, help="with --baseline: alternating runs of each")
    ap.add_argument("--numpy", action="store_true", help="without the compiled record kernels (numpy path)")
    args = ap.parse_args()
    if args.numpy:
        from refpts_env.comm import layouts

        layouts._kernels = lambda: None  # type: ignore[assignment]
    if args.quick:
        args.repeat = 20
    if args.round:
        if args.baseline:
            ab_rounds(args.baseline, args.rounds, args.repeat)
        elif args.json:
            print(json.dumps({"encode_decode_20_us": codec_round_us(args.repeat)}))
        else:
            print(f"encode + decode of 20 objects: {codec_round_us(args.repeat):.1f} us")
        return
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
