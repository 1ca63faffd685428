"""Cost of packet security: signing and verifying per packet, and per frame in a running env.

Run: ``python benchmarks/security.py [--quick] [--frames 60]``. Prints

* per packet (a 300 B and a full 1,398 B packet): the trailer's bytes, and the median time to seal
  (HMAC-SHA256 tag / ECDSA P-256 signature, RFC 6979) and to verify (ECDSA: certificate digest known;
  and the first packet of a sender, which carries its certificate: CA signature + packet signature);
* per episode: building every agent's credentials (``build_credentials``: a CA and one key pair and
  certificate per agent for ECDSA);
* per frame, in the env (``highway``, ``intersection``): step time and bytes on the channel per frame with
  auth off, HMAC and ECDSA, ratios to "off" measured in the same run (needs the pipeline integration of
  ``build_credentials``; skipped otherwise).

ECDSA needs the ``cryptography`` package; without it only HMAC is measured.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from refpts_env.comm.codec import Codec, CodecConfig
from refpts_env.comm.message import LEVELS, RefPtsMessage
from refpts_env.comm.security import build_credentials
from refpts_env.types import ObjectSet, Pose


def median_us(fn: object, repeat: int) -> float:
    """Median wall time of ``fn()`` in microseconds."""
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()  # type: ignore[operator]
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)) * 1e6


def objects(n: int) -> ObjectSet:
    rng = np.random.default_rng(0)
    return ObjectSet(
        pos=rng.uniform(-100, 100, (n, 3)),
        vel=rng.uniform(-30, 30, (n, 2)),
        size=rng.uniform(1, 10, (n, 3)),
        yaw=rng.uniform(-3, 3, n),
        score=rng.uniform(0, 1, n),
        cls=rng.integers(0, 7, n),
    )


def have_ecdsa() -> bool:
    try:
        import cryptography  # noqa: F401
    except ImportError:
        return False
    return True


def per_packet(repeat: int) -> None:
    """Seal and verify one packet of each size under each scheme."""
    fields = LEVELS["pos_vel_size"]
    print(f"per packet (median of {repeat}):")
    print(f"{'scheme':8} {'packet B':>8} {'trailer B':>9} {'seal us':>8} {'verify us':>9} {'first+cert us':>14}")
    for scheme in ["hmac", *(["ecdsa"] if have_ecdsa() else [])]:
        cfg = CodecConfig(auth=True, auth_scheme=scheme)
        codec = Codec(cfg)
        for n in (16, 70):  # about 300 B and a full 1,398 B packet
            creds = build_credentials(cfg, 2)
            signer, verifier = creds[1].signer, creds[0].verifier
            msg = RefPtsMessage(1, 0, 1.0, Pose(0.0, 0.0, 0.0), fields, objects(n))
            first = codec.encode(msg, signer, now=1.0)[0]  # ECDSA: carries the certificate
            later = codec.encode(msg, signer, now=1.2)[0]  # digest only
            start = len(later) - cfg.trailer_bytes[0]
            body = later[:start]
            unsecured = Codec(CodecConfig())
            plain = unsecured.encode(msg)[0]  # the same packet without security
            t_seal = median_us(lambda b=body, s=signer: s.seal(b, 1, 1.2), repeat)  # type: ignore[union-attr]
            codec.check_packet(first, verifier, 1.05)  # the receiver learns the certificate
            t_ver = median_us(lambda p=later, v=verifier, c=codec: c.check_packet(p, v, 1.25), repeat)
            t_plain = median_us(lambda p=plain, c=unsecured: c.check_packet(p), repeat)
            cert = ""
            if scheme == "ecdsa":  # a receiver meeting the sender: CA signature + packet signature
                from refpts_env.comm.signing import EcdsaVerifier

                anchor = verifier.anchor  # type: ignore[union-attr]
                t_new = median_us(lambda a=anchor: EcdsaVerifier(a), max(5, repeat // 5))
                t_first = median_us(
                    lambda a=anchor, p=first, c=codec: c.check_packet(p, EcdsaVerifier(a), 1.05), max(5, repeat // 5)
                )
                cert = f"{t_first - t_new - t_plain:14.1f}"
            print(
                f"{scheme:8} {len(later):8d} {cfg.trailer_bytes[0]:5d}/{cfg.trailer_bytes[1]:<3d} {t_seal:8.1f} "
                f"{t_ver - t_plain:9.1f} {cert}"
            )
    print("(trailer: usual / with the full certificate; verify: check_packet of the secured packet minus that of")
    print(" the same packet unsecured; first+cert: a receiver that has not learnt the certificate yet)\n")


def per_episode(repeat: int) -> None:
    print(f"credentials per episode (median of {repeat}):")
    for scheme in ["hmac", *(["ecdsa"] if have_ecdsa() else [])]:
        cfg = CodecConfig(auth=True, auth_scheme=scheme)
        for n in (3, 4, 16):
            t = median_us(lambda c=cfg, k=n: build_credentials(c, k), repeat)
            print(f"  {scheme:6} {n:3d} agents: {t / 1000:7.2f} ms")
    print()


def per_frame(frames: int) -> None:
    """Env step time and channel bytes per frame for auth off / hmac / ecdsa (same seed, same run)."""
    import refpts_env.pipeline
    from refpts_env.env import parallel_env

    if not hasattr(refpts_env.pipeline, "build_credentials"):
        print("per frame: skipped (the pipeline does not build credentials: apply the security pipeline patch)")
        return
    print(f"per frame ({frames} frames, idle actions, seed 0):")
    print(f"{'scenario':13} {'auth':6} {'ms/step':>8} {'x off':>6} {'B/frame':>8} {'x off':>6} {'packets/frame':>13}")
    modes = [("off", {}), ("hmac", {"auth": True})]
    if have_ecdsa():
        modes.append(("ecdsa", {"auth": True, "auth_scheme": "ecdsa"}))
    for scenario in ("highway", "intersection"):
        base_t = base_b = None
        for name, codec in modes:
            env = parallel_env(scenario, codec=codec, duration_s=3600.0)
            env.reset(seed=0)
            ch = env.pipeline.channel
            sent = [0, 0]
            send = ch.send

            def counting(now, src, packets, measured_at, send=send, sent=sent):
                sent[0] += sum(len(p) for p in packets)
                sent[1] += len(packets)
                return send(now, src, packets, measured_at=measured_at)

            ch.send = counting
            acts = {a: env.action_space(a).sample() * 0 for a in env.agents}
            t0 = time.perf_counter()
            for _ in range(frames):
                env.step(acts)
            dt = (time.perf_counter() - t0) / frames * 1000
            env.close()
            bpf = sent[0] / frames
            base_t, base_b = (dt, bpf) if base_t is None else (base_t, base_b)
            print(
                f"{scenario:13} {name:6} {dt:8.1f} {dt / base_t:6.2f} {bpf:8.0f} {bpf / base_b:6.2f} "
                f"{sent[1] / frames:13.1f}"
            )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=300)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--quick", action="store_true", help="50 repeats, 20 frames")
    args = ap.parse_args()
    if args.quick:
        args.repeat, args.frames = 50, 20
    per_packet(args.repeat)
    per_episode(max(5, args.repeat // 10))
    per_frame(args.frames)


if __name__ == "__main__":
    main()
