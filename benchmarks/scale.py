"""Scale of the cooperative pipeline on SUMO: agents 1 -> 32, vehicles 50 -> 400, per call, cold start, vector env.

Prints figures and the issue-13 targets with "met" / "not met" (nothing is asserted). Every ratio is
taken against a baseline measured in the same run (the machine is shared). Sections:

1. The scenario's 4 agents, the same with its 3 senders send-only (``senders.role = "send_only"``),
   then agents 1, 2, 4, 8, 16, 32 (``spaced_agents``, full pipeline, ``highway`` at its normal traffic):
   env frames/s, the bare libsumo loop on the same traffic seed (``env_step.compare``), and the
   exclusive per-stage time (``env_step.StageTimer``; the senders' fusion and tracker apart).
2. Vehicles ~50 -> ~400 (``backend.sumo.traffic_scale`` 0.5, 1, 2, 4) with 4 agents, same columns.
3. Per call at realistic sizes: fuse() of 1 sender x 50 points, tracker update 10 x 10, encode +
   decode (receiver) of a 20-object message, detection of all 4 agents on a ~100-vehicle SUMO world
   (the pipeline's batched ``DetectorBatch.detect_all``, each agent from its own stream).
4. highway-env: the env (ground-truth pipeline) against a plain highway-env step.
5. Cold start: a fresh process (bytecode compiled, as installed), first episode against later ones; medians
   of 3 processes.
6. Vector env (:mod:`refpts_env.vector_env`): aggregate frames/s with 1 and 2 worker processes.

Writes ``scale.csv``, ``scale.png`` (if matplotlib is installed), ``report.txt`` and ``command.txt``
(command and git commit) under ``--out`` (default ``experiments/results/scale``).

Run: ``python benchmarks/scale.py [--quick] [--frames 60] [--repeats 2] [--out DIR] [--no-vector]``
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import itertools
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from env_step import STAGES, StageTimer, compare, scenario, timed_steps
from fusion import _moving, _scenes, per_call_us
from timing import best_mean_us

from refpts_env.comm.message import Fields, RefPtsMessage
from refpts_env.comm.receiver import Receiver
from refpts_env.env import parallel_env
from refpts_env.tracking import Tracker

ROOT = Path(__file__).resolve().parent.parent
AGENTS = (1, 2, 4, 8, 16, 32)
TRAFFIC = (0.5, 1.0, 2.0, 4.0)
SENDER_STAGES = ("fusion (senders)", "tracker (senders)")
ALL_STAGES = (*STAGES, *SENDER_STAGES)


# ---------------------------------------------------------------------- env figures
def stage_run(cfg: Any, frames: int, seed: int) -> tuple[dict[str, float], float]:
    """Exclusive ms per frame per stage (senders' fusion and tracker apart) and the total, one run."""
    env = parallel_env(cfg)
    try:
        env.reset(seed=seed)
        timer = StageTimer()
        for name in SENDER_STAGES:
            timer.seconds[name] = 0.0
        p = env.pipeline
        for i, a in enumerate(cfg.agents):
            # Wrapped first: instrument's outer wrapper then keeps ~0 of it. Send-only senders have neither.
            if a.role != "ego" and p.fusions[i] is not None:
                timer.wrap(p.fusions[i], "fuse", SENDER_STAGES[0])
                timer.wrap(p.trackers[i], "update", SENDER_STAGES[1])
        timer.instrument(env)
        total, n = timed_steps(env, timer, frames)
    finally:
        env.close()
    return {k: 1e3 * v / n for k, v in timer.seconds.items()}, 1e3 * total / n


def env_case(label: str, cfg: Any, frames: int, seed: int, repeats: int, **extra: Any) -> dict[str, Any]:
    """One row: env and bare frames/s, median ratio of (env, bare) pairs, per-stage ms."""
    run, bare, ratio = compare(cfg, frames, seed, repeats, "idle")
    per, total = stage_run(cfg, frames, seed)
    row = {
        "case": label,
        "agents": len(cfg.agents),
        "vehicles": float(np.mean(run.vehicles)),
        "env_fps": run.fps,
        "bare_fps": bare,
        "env_ms": 1e3 / run.fps,
        "bare_ms": 1e3 / bare,
        "ratio": ratio,
        "stage_total_ms": total,
        **extra,
    }
    row.update({f"ms_{k}": per[k] for k in ALL_STAGES})
    return row


def print_rows(title: str, rows: list[dict[str, Any]]) -> None:
    """The env rows and their per-stage ms per frame."""
    print(f"\n{title}")
    print(f"{'case':<26} {'veh':>5} {'env f/s':>8} {'bare f/s':>8} {'env ms':>8} {'ratio':>7}")
    for r in rows:
        print(
            f"{r['case']:<26} {r['vehicles']:5.0f} {r['env_fps']:8.1f} {r['bare_fps']:8.1f} {r['env_ms']:8.2f} "
            f"{r['ratio']:6.2f}x"
        )
    short = {"policy+encode": "pol+enc", "observation": "obs", "fusion (senders)": "fus(snd)"}
    short["tracker (senders)"] = "trk(snd)"
    names = [short.get(k, k[:8]) for k in ALL_STAGES]
    print("per-stage exclusive ms/frame (fusion/tracker: the ego's; (snd): the senders')")
    print(f"{'case':<26} " + " ".join(f"{n:>8}" for n in names) + f" {'glue':>8}")
    for r in rows:
        vals = [r[f"ms_{k}"] for k in ALL_STAGES]
        glue = r["stage_total_ms"] - sum(vals)
        print(f"{r['case']:<26} " + " ".join(f"{v:8.3f}" for v in vals) + f" {glue:8.3f}")


def growth_lines(rows: list[dict[str, Any]]) -> list[str]:
    """Per doubling of agents: total and per-stage growth factors, the fastest-growing stages named."""
    out = []
    for a, b in itertools.pairwise(rows):
        big = [k for k in ALL_STAGES if b[f"ms_{k}"] > 0.05 * b["env_ms"] and a[f"ms_{k}"] > 0.01]
        g = {k: b[f"ms_{k}"] / a[f"ms_{k}"] for k in big}
        top = sorted(g.items(), key=lambda kv: -kv[1])[:3]
        out.append(
            f"{a['agents']:>2} -> {b['agents']:>2} agents: env ms x{b['env_ms'] / a['env_ms']:.2f}; "
            + ", ".join(f"{k} x{v:.2f}" for k, v in top)
        )
    return out


# ---------------------------------------------------------------------- per call
def per_call(repeats: int, inner: int) -> dict[str, float]:
    """Microseconds per call: fuse 1 x 50, tracker 10 x 10, encode + decode 20 objects, detect 4 agents."""
    own = _scenes(np.random.default_rng(0))[(1, 50)][0]
    rng = np.random.default_rng(1)
    xy0, vel = rng.uniform(-15, 15, (10, 2)), rng.normal(0, 8, (10, 2))
    frames = [_moving(rng, xy0 + vel * 0.2 * k) for k in range(inner * (repeats + 1) + 10)]
    tr = Tracker()
    step = iter(range(len(frames)))

    def track() -> object:
        k = next(step)
        return tr.update(frames[k], False, 0.2 * k)

    out = {"fuse_1x50_us": per_call_us(repeats, inner), "tracker_10x10_us": best_mean_us(track, repeats, inner)}
    env = parallel_env(scenario("sumo", "full"))
    try:
        env.reset(seed=0)
        for _ in range(5):
            env.step(dict.fromkeys(env.agents, 0))
        world, p = env.world, env.pipeline
        # As the pipeline detects: every agent in one batched pass, each from its own stream.
        det_rngs = [np.random.default_rng([2, i]) for i in range(p.n)]
        out["vehicles"] = float(len(world))
        out["detect_4_agents_us"] = best_mean_us(
            lambda: p.detector_batch.detect_all(world, range(p.n), det_rngs), repeats, inner
        )
        objs = own.take(np.arange(20))  # 20 of the synthetic scene's detections (velocity, size, yaw, score)
        rx = Receiver(p.codec, p.credentials[0].verifier, own_id=0, senders=range(p.n))
        seq = iter(range(1, 10**9))
        # What the sender's world gives (its pose: 1.5 us) and the fields are looked up once: the timed call
        # builds the message (a new sequence number), encodes it and the receiver accepts and decodes it.
        pose, fields, signer = world.agent_pose(1), Fields.VEL | Fields.SIZE, p.credentials[1].signer

        def codec_round() -> object:
            msg = RefPtsMessage(1, next(seq), 0.0, pose, fields, objs)
            return rx.accept_many(p.codec.encode(msg, signer, now=0.0), now=0.0)

        assert len(codec_round()[0].objects) == 20  # type: ignore[index]
        out["encode_decode_20_us"] = best_mean_us(codec_round, repeats, inner)
    finally:
        env.close()
    return out


# ---------------------------------------------------------------------- cold start, vector
_COLD = """
import time; t0 = time.perf_counter()
import json, sys
from refpts_env.env import parallel_env
env = parallel_env("highway", pipeline="full", duration_s={dur})
eps = []
for k in range(3):
    t = time.perf_counter()
    env.reset(seed=k)
    while env.agents:
        env.step(dict.fromkeys(env.agents, 0))
    eps.append(time.perf_counter() - (t0 if k == 0 else t))
env.close()
print(json.dumps(eps))
"""


def cold_start(duration_s: float, runs: int = 3) -> tuple[float, float]:
    """(first episode incl. imports and env creation, later episodes), seconds: medians over ``runs`` fresh
    processes.

    Every process finds compiled bytecode, as a fresh process of an installed package does: a first
    process writes it to a temporary ``PYTHONPYCACHEPREFIX`` (pip compiles site-packages at install;
    this checkout's own modules would otherwise be compiled from source in every process wherever
    ``PYTHONDONTWRITEBYTECODE`` is set, as on the benchmark machine).
    """
    with tempfile.TemporaryDirectory() as cache:
        env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
        env["PYTHONPYCACHEPREFIX"] = cache
        code = _COLD.format(dur=duration_s)
        subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT, env=env)
        firsts, laters = [], []
        for _ in range(runs):
            res = subprocess.run(
                [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT, env=env
            )
            eps = json.loads(res.stdout.strip().splitlines()[-1])
            firsts.append(eps[0])
            laters.append(float(np.median(eps[1:])))
    return float(np.median(firsts)), float(np.median(laters))


def vector_fps(workers: int, steps: int) -> tuple[float, float]:
    """(aggregate frames/s of ``workers`` envs over ``steps`` batched steps, seconds to start the workers)."""
    from refpts_env.vector_env import make_vector_env

    t0 = time.perf_counter()
    with make_vector_env("highway", workers, observation="flat", duration_s=3600.0) as venv:
        venv.reset(seed=0)
        start = time.perf_counter() - t0
        act = np.zeros(workers, np.int64)
        for _ in range(3):
            venv.step(act)
        t1 = time.perf_counter()
        for _ in range(steps):
            venv.step(act)
        return workers * steps / (time.perf_counter() - t1), start


# ---------------------------------------------------------------------- report
def verdict(value: float, limit: float) -> str:
    return "met" if value <= limit else "not met"


def targets(res: dict[str, Any]) -> list[tuple[str, str, str, str]]:
    """(target, limit, measured, met / not met) rows."""
    a = {r["agents"]: r for r in res["agents"]}
    base = res["scenario4"]
    pc = res["per_call"]
    rows = [
        ("full pipeline, 4 agents vs bare libsumo", 2.5, base["ratio"], "x"),
        ("1 ego + 3 send-only senders vs bare libsumo", 1.5, res["send_only"]["ratio"], "x"),
        ("8 agents vs 4-agent time", 2.0, a[8]["env_ms"] / a[4]["env_ms"], "x"),
        ("fuse() 1 sender x 50 points", 100.0, pc["fuse_1x50_us"], " us"),
        ("tracker update 10 x 10", 50.0, pc["tracker_10x10_us"], " us"),
        ("encode + decode, 20-object message", 20.0, pc["encode_decode_20_us"], " us"),
        (f"detection, 4 agents, {pc['vehicles']:.0f} vehicles", 300.0, pc["detect_4_agents_us"], " us"),
        ("highway-env backend vs plain highway-env", 1.15, res["highway_env_ratio"], "x"),
        ("cold start: first episode minus later ones", 2.0, res["cold_first_s"] - res["cold_later_s"], " s"),
    ]
    return [(t, f"<= {lim:g}{u}", f"{v:.3f}{u}", verdict(v, lim)) for t, lim, v, u in rows]


def write_outputs(out: Path, res: dict[str, Any], report: str, argv: list[str]) -> None:
    """CSV of every env row, the PNG plot, the printed report and the command with the git commit."""
    out.mkdir(parents=True, exist_ok=True)
    rows = [{"section": "agents", **r} for r in res["agents"]] + [{"section": "vehicles", **r} for r in res["traffic"]]
    rows.append({"section": "scenario", **res["scenario4"]})
    rows.append({"section": "send_only", **res["send_only"]})
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with (out / "scale.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    (out / "report.txt").write_text(report)
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=ROOT).stdout.strip()
    # Changes to the code, not to this run's own outputs.
    spec = [".", f":(exclude){out.resolve().relative_to(ROOT)}"] if out.resolve().is_relative_to(ROOT) else ["."]
    status = ["git", "status", "--porcelain", "--", *spec]
    dirty = subprocess.run(status, capture_output=True, text=True, cwd=ROOT).stdout.strip()
    cmd = ("python benchmarks/scale.py " + " ".join(argv)).strip()
    note = " (with uncommitted changes)" if dirty else ""
    (out / "command.txt").write_text(f"{cmd}\ncommit {commit}{note}\n")
    plot(out / "scale.png", res)


def plot(path: Path, res: dict[str, Any]) -> None:
    """Frames/s and stacked per-stage ms against agents and against vehicles (skipped without matplotlib)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no plot")
        return
    fig, ax = plt.subplots(2, 2, figsize=(12, 8))
    colors = plt.get_cmap("tab20")(np.arange(len(ALL_STAGES)) % 20)
    for col, (rows, xkey, xlabel) in enumerate(
        ((res["agents"], "agents", "connected agents"), (res["traffic"], "vehicles", "vehicles (mean)"))
    ):
        x = [r[xkey] for r in rows]
        ax[0, col].plot(x, [r["env_fps"] for r in rows], "o-", label="env (full pipeline)")
        ax[0, col].plot(x, [r["bare_fps"] for r in rows], "s--", label="bare libsumo")
        ax[0, col].set(xlabel=xlabel, ylabel="frames/s", yscale="log")
        ax[0, col].legend()
        bottom = np.zeros(len(rows))
        for k, color in zip(ALL_STAGES, colors, strict=True):
            v = np.array([r[f"ms_{k}"] for r in rows])
            ticks = [str(xx if xkey == "agents" else round(xx)) for xx in x]
            ax[1, col].bar(ticks, v, bottom=bottom, label=k, color=color)
            bottom += v
        ax[1, col].set(xlabel=xlabel, ylabel="ms per frame (exclusive)")
    ax[1, 0].legend(fontsize=7, ncol=2)
    fig.suptitle("refpts-env scale, SUMO highway (ratios to bare libsumo measured in the same run)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


@contextlib.contextmanager
def tee(buf: io.StringIO) -> Iterator[None]:
    """Print to stdout and into ``buf``."""

    class _Tee(io.TextIOBase):
        def write(self, s: str) -> int:
            sys.__stdout__.write(s)
            sys.__stdout__.flush()
            return buf.write(s)

    old, sys.stdout = sys.stdout, _Tee()
    try:
        yield
    finally:
        sys.stdout = old


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Every section, printed as it goes; the results."""
    f, rep, seed = args.frames, args.repeats, args.seed
    big = max(5, f // 3)  # fewer frames for 16 and 32 agents (each frame costs several times more)
    res: dict[str, Any] = {}
    res["scenario4"] = env_case("highway, its 4 agents", scenario("sumo", "full"), f, seed, rep)
    only = scenario("sumo", "full", **{"senders.role": "send_only"})
    res["send_only"] = env_case("1 ego + 3 send-only", only, f, seed, rep)
    res["agents"] = [
        env_case(f"{n} agents", scenario("sumo", "full", n), f if n <= 8 else big, seed, rep) for n in AGENTS
    ]
    print_rows("1. agents (full pipeline, traffic_scale 1)", [res["scenario4"], res["send_only"], *res["agents"]])
    print("growth per doubling of agents (stages above 5 % of the frame, fastest first):")
    for line in growth_lines(res["agents"]):
        print("  " + line)
    res["traffic"] = [
        env_case(f"traffic x{s:g}", scenario("sumo", "full", 4, **{"backend.sumo.traffic_scale": s}), f, seed, rep)
        for s in TRAFFIC
    ]
    for r, s in zip(res["traffic"], TRAFFIC, strict=True):
        r["traffic_scale"] = s
    print_rows("2. vehicles (full pipeline, 4 agents)", res["traffic"])
    res["per_call"] = pc = per_call(args.call_repeats, args.call_inner)
    print("\n3. per call (best of repeats, us)")
    for k, v in pc.items():
        print(f"  {k:<22} {v:10.1f}")
    hw = scenario("highway_env", "ground_truth")
    _, bare_hw, res["highway_env_ratio"] = compare(hw, args.hw_frames, seed, rep, "idle")
    print(
        f"\n4. highway-env GT pipeline vs plain highway-env: {res['highway_env_ratio']:.2f}x (bare {bare_hw:.1f} f/s)"
    )
    res["cold_first_s"], res["cold_later_s"] = first, later = cold_start(args.cold_duration)
    print(f"\n5. cold start: first episode {first:.2f} s (imports + env + episode), later ones {later:.2f} s")
    if not args.no_vector:
        print("\n6. vector env (refpts_env.vector_env, highway, full pipeline, learner + 3 planner agents)")
        res["vector"] = {}
        for w in (1, 2):
            fps, start = vector_fps(w, args.vector_steps)
            res["vector"][w] = fps
            print(f"  {w} worker(s): {fps:7.1f} aggregate frames/s (workers started and reset in {start:.1f} s)")
        print(f"  2 workers / 1 worker: {res['vector'][2] / res['vector'][1]:.2f}x (2 shared cores)")
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=60, help="timed SUMO frames per env run")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--hw-frames", type=int, default=20)
    ap.add_argument("--call-repeats", type=int, default=5)
    ap.add_argument("--call-inner", type=int, default=200)
    ap.add_argument("--cold-duration", type=float, default=10.0, help="episode length (s) of the cold-start run")
    ap.add_argument("--vector-steps", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-vector", action="store_true")
    ap.add_argument("--quick", action="store_true", help="about a minute: fewer frames, repeats and calls")
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results" / "scale")
    args = ap.parse_args()
    if args.quick:
        args.frames, args.repeats, args.hw_frames = 12, 1, 4
        args.call_repeats, args.call_inner, args.cold_duration, args.vector_steps = 3, 40, 3.0, 15
    buf = io.StringIO()
    load0 = os.getloadavg()[0]
    with tee(buf):
        mode = "quick" if args.quick else "full"
        print(f"scale benchmark ({mode}): {args.frames} SUMO frames a run (16, 32 agents: 1/3), best of {args.repeats}")
        res = run(args)
        print("\ntargets (issue 13; ratios to baselines measured in this run)")
        print(f"{'target':<50} {'limit':>10} {'measured':>12}  verdict")
        for t, lim, val, ok in targets(res):
            print(f"{t:<50} {lim:>10} {val:>12}  {ok}")
        print(
            f"load average (1 min) at the start {load0:.2f}, at the end {os.getloadavg()[0]:.2f} (2 cores): absolute\n"
            "  figures (per call, cold start) are slower than on a quiet machine; the ratios are same-run."
        )
    write_outputs(args.out, res, buf.getvalue(), sys.argv[1:])
    print(f"wrote {args.out}/scale.csv, scale.png, report.txt, command.txt")


if __name__ == "__main__":
    main()
