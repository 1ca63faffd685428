"""What the loaded channel and the sized payloads cost per frame, against the rest of the frame.

Run: ``python benchmarks/schemes.py [--frames 60] [--repeats 3]``. SUMO ``highway`` (4 agents, ~100
vehicles), idle actions. Per configuration: milliseconds per frame spent in the channel (every public
channel call the pipeline makes: ``set_scene``, ``send``, ``send_payload``, ``deliver``,
``payload_deliveries``, ``frame_report``, ``recent_delivery_ratio``), the rest of ``env.step``, and their
ratio (the target: channel under a tenth of the rest; each row says whether it is met). Best of
``--repeats`` per configuration; the ratio is the median of the runs' ratios.

``--trace DIR`` also records, per configuration, every channel call of the timed frames (with the
channel's construction) into ``DIR``; ``--replay DIR [--repeats N]`` replays those calls on a fresh channel
and prints its CPU milliseconds per frame (best of N) and a digest of everything the channel returned. The
replay imports whichever ``refpts_env`` the interpreter has, so the same traces time two versions of the
channel, apart from the rest of the frame and its noise (``OTHER_VENV/bin/python benchmarks/schemes.py
--replay DIR`` against this checkout's interpreter; record with the newer of the two, whose channel has
every attribute the older one reads); equal digests say they computed the same.

Configurations: reference points (``refpts_vs``) on the default channel; the same with every background
vehicle a V2X station (penetration 1.0: ~100 stations sending CAMs) and the full radio (3GPP propagation,
Sepulcre contention); a 40,000 KB BEV map per sender (``bev_features``) on the default 6 Mbit/s channel, on
the loaded one and at unlimited capacity (every fragment delivered).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import math
import pickle
import time
from pathlib import Path
from typing import Any

import numpy as np

from refpts_env.comm.channel import Channel
from refpts_env.env import RefPtsParallelEnv

CHANNEL_CALLS = (
    "set_scene",
    "send",
    "send_payload",
    "deliver",
    "payload_deliveries",
    "frame_report",
    "recent_delivery_ratio",
)
RADIO = {
    "penetration": 1.0,
    "background": {"model": "cam"},
    "propagation": {"model": "3gpp"},
    "contention": {"model": "sepulcre"},
}
TARGET_RATIO = 0.1  # the channel's cost must stay under a tenth of the rest of the frame (issue 10)
CASES: dict[str, dict[str, Any]] = {
    "refpts_vs, default channel": {"fusion": "refpts_vs"},
    "refpts_vs, 100 stations + radio": {"fusion": "refpts_vs", "channel": RADIO},
    "bev 40,000 KB, 6 Mb/s": {"fusion": "bev_features"},
    "bev 40,000 KB, 6 Mb/s + radio": {"fusion": "bev_features", "channel": RADIO},
    "bev 40,000 KB, unlimited": {"fusion": "bev_features", "channel": {"capacity_bps": math.inf}},
}


def measure(kw: dict[str, Any], frames: int, trace: Path | None = None) -> tuple[float, float, int]:
    """(channel ms/frame, rest ms/frame, background stations) of one run; the channel calls into ``trace``."""
    env = RefPtsParallelEnv("highway", duration_s=3600.0, **kw)
    spent = [0.0]
    calls: list[tuple[str, tuple[Any, ...], dict[str, Any]]] = []
    try:
        env.reset(seed=0)
        ch = env.pipeline.channel
        for name in CHANNEL_CALLS:
            fn = getattr(ch, name)

            def timed(*a: Any, _fn: Any = fn, _name: str = name, **k: Any) -> Any:
                if trace is not None:
                    calls.append((_name, tuple(x.copy() if isinstance(x, np.ndarray) else x for x in a), dict(k)))
                t0 = time.perf_counter()
                try:
                    return _fn(*a, **k)
                finally:
                    spent[0] += time.perf_counter() - t0

            setattr(ch, name, timed)
        for _ in range(3):  # warm up (queues fill, tables build)
            env.step(dict.fromkeys(env.agents, 0))
        if trace is not None:
            # The channel as the timed frames find it (its generators included), less the timing wrappers.
            state = pickle.dumps({k: v for k, v in vars(ch).items() if k not in CHANNEL_CALLS})
            calls.clear()
        spent[0] = 0.0
        t0 = time.perf_counter()
        for _ in range(frames):
            env.step(dict.fromkeys(env.agents, 0))
        total = time.perf_counter() - t0
        radio = ch._radio
        n_st = radio.flows.n_stations if radio is not None else 0
    finally:
        env.close()
    if trace is not None:
        trace.write_bytes(pickle.dumps({"channel": state, "calls": calls, "frames": frames}))
    return 1e3 * spent[0] / frames, 1e3 * (total - spent[0]) / frames, n_st


def _digest(h: Any, value: Any) -> None:
    """Feed everything a channel call returned into the hash ``h``."""
    if isinstance(value, (list, tuple)):
        h.update(b"L%d" % len(value))
        for v in value:
            _digest(h, v)
    elif isinstance(value, np.ndarray):
        h.update(str(value.dtype).encode() + np.ascontiguousarray(value).tobytes())
    elif isinstance(value, float):
        h.update(np.float64(value).tobytes())
    elif dataclasses.is_dataclass(value):
        for f in dataclasses.fields(value):
            _digest(h, getattr(value, f.name))
        if type(value).__name__ == "PayloadDelivery":
            _digest(h, value.arrived)  # type: ignore[attr-defined]
    else:
        h.update(repr(value).encode())


def replay(path: Path, repeats: int) -> tuple[float, str]:
    """(best CPU ms per frame, digest of the results) of the channel calls recorded in ``path``."""
    rec = pickle.loads(path.read_bytes())

    def fresh() -> Channel:
        ch = object.__new__(Channel)
        ch.__dict__.update(pickle.loads(rec["channel"]))
        return ch

    ch = fresh()
    h = hashlib.sha256()
    for name, a, k in rec["calls"]:
        _digest(h, getattr(ch, name)(*a, **k))
    best = math.inf
    for _ in range(repeats):
        ch = fresh()
        t0 = time.thread_time()  # CPU time: less noisy than wall time on a loaded machine
        for name, a, k in rec["calls"]:
            getattr(ch, name)(*a, **k)
        best = min(best, time.thread_time() - t0)
    return 1e3 * best / rec["frames"], h.hexdigest()[:16]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--trace", type=Path, default=None, help="record each configuration's channel calls here")
    ap.add_argument("--replay", type=Path, default=None, help="replay the channel calls recorded here")
    a = ap.parse_args()
    if a.replay is not None:
        print(f"channel calls replayed, CPU ms per frame, best of {a.repeats}")
        for i, name in enumerate(CASES):
            ms, digest = replay(a.replay / f"case{i}.pkl", a.repeats)
            print(f"{name:34s}{ms:9.3f}  {digest}")
        return
    if a.trace is not None:
        a.trace.mkdir(parents=True, exist_ok=True)
    print(f"SUMO highway, {a.frames} frames, best of {a.repeats}")
    print(f"{'':34s}{'channel ms':>11s}{'rest ms':>9s}{'ratio':>8s}{'stations':>10s}  target (< {TARGET_RATIO})")
    for i, (name, kw) in enumerate(CASES.items()):
        trace = None if a.trace is None else a.trace / f"case{i}.pkl"
        runs = [measure(kw, a.frames, trace if r == 0 else None) for r in range(a.repeats)]
        ch_ms = min(r[0] for r in runs)
        rest = min(r[1] for r in runs)
        ratio = float(np.median([r[0] / r[1] for r in runs]))
        verdict = "target met" if ratio < TARGET_RATIO else "target not met"
        print(f"{name:34s}{ch_ms:11.2f}{rest:9.2f}{ratio:8.3f}{runs[0][2]:10d}  {verdict}")


if __name__ == "__main__":
    main()
