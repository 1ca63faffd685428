"""Env speed against the bare backend doing the same simulation steps (prints figures; nothing is asserted).

Figures (issue 2 and 4):

1. ``highway`` on SUMO and on highway-env with ``pipeline="ground_truth"`` (perfect perception):
   env frames/s and the ratio of env time per frame to the bare backend's time for the same
   simulation steps with ground-truth readout (:func:`~refpts_env.backends.sumo.bare_sumo_loop`,
   :func:`~refpts_env.backends.highway.bare_highway_loop`), both measured in this run.
   Targets: SUMO (~100 vehicles, 4 agents) >= 400 frames/s and <= 2x bare; highway-env <= 1.15x bare.
2. Scaling with 2, 4, 8, 16 agents (``agents`` overridden with agents spaced along the lanes).
3. The whole pipeline on (``pipeline="full"``, default fusion) against the same bare backend; beside
   the 4-full-agent case, in the same run, the same scenario with its three senders send-only
   (``senders.role = "send_only"``: they perceive and broadcast, and receive, fuse and track nothing;
   issue 13: 1 ego + 3 send-only senders <= 1.5x the bare libsumo loop). With the same (idle) actions
   both drive the same traffic and the bare loop is the same, so the difference is the senders'
   receiving side.
4. Per-stage time of the full pipeline (backend, localization, detect, policy+encode, channel,
   decode, fusion, tracker, metrics, observation), measured by wrapping the stage objects'
   methods with exclusive timers (a timed call inside another timed call is not counted twice).

Every env figure is the best of ``--repeats`` runs (the least disturbed on a shared machine); the
env and its baseline are measured alternately in the same process. The SUMO baseline runs the same
traffic seed the env derives from its reset seed, with the same agents at the same spawn points.
``--clock cpu`` times env and baseline by this process's CPU time (``time.process_time``; libsumo and
highway-env run in-process) instead of wall time: steadier on a machine other jobs load.

Run: ``python benchmarks/env_step.py [--frames 150] [--repeats 3] [--actions idle|random] [--clock wall|cpu]
[--quick] [--send-only] [--backend-only]``
(``--send-only``: only the 4-full-agent and send-only rows of section 3 and their stage breakdowns;
``--backend-only``: only ``SumoBackend.step`` on the ``highway`` scenario against the bare libsumo loop, see
:func:`backend_only`).
"""

from __future__ import annotations

import argparse
import time
import types
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import refpts_env.backends.highway.baseline as highway_baseline
import refpts_env.backends.sumo.baseline as sumo_baseline
import refpts_env.env as env_module
from refpts_env.agent_spec import AgentSpec, SpawnSpec
from refpts_env.backends.base import AgentControl
from refpts_env.backends.highway import bare_highway_loop
from refpts_env.backends.sumo import SumoBackend, bare_sumo_loop
from refpts_env.backends.sumo.baseline import bare_steps
from refpts_env.env import RefPtsParallelEnv, parallel_env
from refpts_env.rng import SeedStreams
from refpts_env.scenario import ScenarioConfig, load_scenario

DETECTORS = ("lidar_long", "lidar_short", "camera_mono", "radar")
STAGES = (
    "backend", "localize", "detect", "policy+encode", "channel", "decode", "fusion", "tracker", "metrics",
    "observation",
)  # fmt: skip


def spaced_agents(n: int, lanes: int = 4, start_m: float = 360.0, gap_m: float = 45.0) -> tuple[AgentSpec, ...]:
    """``n`` connected agents spaced along the lanes of a straight highway (the first is the ego).

    Agent ``k`` drives in lane ``k % lanes`` at ``start_m + gap_m * (k // lanes) + 11 * (k % lanes)``
    metres along the road, with the detector profiles of the ``highway`` scenario in turn.
    """
    out = []
    for k in range(n):
        lane, row = k % lanes, k // lanes
        spawn = SpawnSpec(route="main", lane=lane, position_m=start_m + gap_m * row + 11.0 * lane, speed=25.0)
        out.append(
            AgentSpec(
                name="ego" if k == 0 else f"cav{k}",
                role="ego" if k == 0 else "sender",
                detector=DETECTORS[k % len(DETECTORS)],
                vtype="car",
                spawn=spawn,
            )
        )
    return tuple(out)


def scenario(backend: str, pipeline: str, n_agents: int | None = None, **extra: Any) -> ScenarioConfig:
    """The ``highway`` scenario on ``backend`` with ``pipeline``; ``n_agents`` replaces its agents."""
    over: dict[str, Any] = {"backend": backend, "pipeline": pipeline, "duration_s": 3600.0, **extra}
    if n_agents is not None:
        over["agents"] = spaced_agents(n_agents)
    return load_scenario("highway", **over)


@dataclass
class EnvRun:
    """One timed env run: frames, seconds spent in ``step`` and the mean world size."""

    frames: int = 0
    seconds: float = 0.0
    vehicles: list[int] = field(default_factory=list)
    live_agents: list[int] = field(default_factory=list)
    resets: int = 0

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else float("nan")


def _actions(env: RefPtsParallelEnv, kind: str, rng: np.random.Generator) -> dict[str, Any]:
    if kind == "idle":
        return dict.fromkeys(env.agents, 0)  # discrete "keep"
    # random: mostly keep, sometimes faster/slower/lane change (uniform would crash every agent in seconds)
    return {a: int(rng.choice(5, p=[0.6, 0.05, 0.05, 0.15, 0.15])) for a in env.agents}


Clock = Callable[[], float]


def time_env(
    env: RefPtsParallelEnv, frames: int, seed: int, actions: str = "idle", clock: Clock = time.perf_counter
) -> EnvRun:
    """Step ``env`` for ``frames`` frames (reset outside the timing when every agent is done), timed by ``clock``."""
    rng = np.random.default_rng(seed)
    run = EnvRun()
    env.reset(seed=seed)
    while run.frames < frames:
        if not env.agents:
            env.reset()
            run.resets += 1
        act = _actions(env, actions, rng)
        t0 = clock()
        env.step(act)
        run.seconds += clock() - t0
        run.frames += 1
        run.vehicles.append(len(env.world))
        run.live_agents.append(len(env.agents))
    return run


def env_fps(
    cfg: ScenarioConfig, frames: int, seed: int, actions: str = "idle", clock: Clock = time.perf_counter
) -> EnvRun:
    """A fresh env of ``cfg`` timed for ``frames`` frames, then closed."""
    env = parallel_env(cfg)
    try:
        return time_env(env, frames, seed, actions, clock)
    finally:
        env.close()


@contextmanager
def _baseline_clock(module: types.ModuleType, clock: Clock) -> Iterator[None]:
    """Make the baseline ``module`` (which times itself with ``time.perf_counter``) use ``clock`` meanwhile."""
    if clock is time.perf_counter:
        yield
        return
    saved = module.time  # type: ignore[attr-defined]
    module.time = types.SimpleNamespace(perf_counter=clock)  # type: ignore[attr-defined]
    try:
        yield
    finally:
        module.time = saved  # type: ignore[attr-defined]


def bare_fps(cfg: ScenarioConfig, frames: int, seed: int, clock: Clock = time.perf_counter) -> float:
    """Frames/s of the bare backend on the same scene: simulation steps/s over steps per frame."""
    spf = cfg.steps_per_frame
    traffic_seed = SeedStreams(seed).int_seed("traffic")  # what the env's reset(seed) hands its backend
    if cfg.backend.kind == "sumo":
        agents = tuple(a.for_backend("sumo") for a in cfg.agents)
        with _baseline_clock(sumo_baseline, clock):
            return bare_sumo_loop(cfg.backend.sumo, agents, frames * spf, traffic_seed, cfg.sim_dt) / spf
    with _baseline_clock(highway_baseline, clock):
        return bare_highway_loop(cfg.backend.highway_env, len(cfg.agents), frames, spf, traffic_seed)


def compare(
    cfg: ScenarioConfig, frames: int, seed: int, repeats: int, actions: str, clock: Clock = time.perf_counter
) -> tuple[EnvRun, float, float]:
    """Best env run, best bare frames/s, and the median ratio of ``repeats`` back-to-back (env, bare) pairs.

    The ratio is taken per pair (env and bare measured one right after the other) so that a load
    change on the shared machine between repeats does not leak into it.
    """
    best: EnvRun | None = None
    bare = 0.0
    ratios = []
    for _ in range(repeats):
        r = env_fps(cfg, frames, seed, actions, clock)
        b = bare_fps(cfg, frames, seed, clock)
        ratios.append(b / r.fps)
        if best is None or r.fps > best.fps:
            best = r
        bare = max(bare, b)
    assert best is not None
    return best, bare, float(np.median(ratios))


def _row(label: str, run: EnvRun, bare: float, ratio: float, target: str = "") -> str:
    return (
        f"{label:<34} {np.mean(run.vehicles):6.0f} {np.mean(run.live_agents):5.1f} {run.fps:8.1f} {bare:8.1f} "
        f"{1e3 / run.fps:7.2f} {1e3 / bare:7.2f} {ratio:6.2f}x  {target}"
    )


HEADER = (
    f"{'case':<34} {'veh':>6} {'live':>5} {'env f/s':>8} {'bare f/s':>8} {'env ms':>7} {'bare ms':>7} "
    f"{'ratio':>7}  target"
)


# ---------------------------------------------------------------------- the SUMO backend alone
def backend_only(
    cfg: ScenarioConfig, frames: int, seed: int, actions: str = "idle", clock: Clock = time.perf_counter
) -> tuple[float, float, float, float]:
    """Seconds per frame of ``SumoBackend.step`` alone and of the bare loop, each also less its simulationStep time.

    Both run ``frames`` frames of ``cfg``'s traffic (the seed the env derives) after the same reset, one after
    the other in this process: first the backend's ``step`` (``actions="random"``: random accelerations within
    +-1 m/s^2 and a lane change every 25 frames; idle: none), then :func:`~refpts_env.backends.sumo.baseline.
    bare_steps` for the same simulation steps. The time inside ``simulationStep`` is split out, so the
    difference of the own-work figures is the backend's cost over the bare loop, steadier than the totals.

    Returns:
        (backend s/frame, its own work s/frame, bare s/frame, its own work s/frame).
    """
    spf = cfg.steps_per_frame
    traffic_seed = SeedStreams(seed).int_seed("traffic")
    agents = tuple(a.for_backend("sumo") for a in cfg.agents)
    n = len(agents)
    rng = np.random.default_rng(seed)
    controls = []
    for k in range(frames):
        lane = np.zeros(n, np.int64)
        if actions == "random" and k % 25 == 0:
            lane[k // 25 % n] = 1 if k // 25 % 2 else -1
        accel = rng.uniform(-1.0, 1.0, n) if actions == "random" else np.zeros(n)
        controls.append(AgentControl(accel, lane))
    out: list[float] = []
    for bare in (False, True):
        backend = SumoBackend(cfg.backend.sumo, agents, cfg.sim_dt)
        try:
            backend.reset(traffic_seed)
            sim = backend.simulation
            real_step = sim.simulationStep
            inside = [0.0]

            def timed_step(real_step: Callable[[], Any] = real_step, inside: list[float] = inside) -> None:
                t = clock()
                real_step()
                inside[0] += clock() - t

            sim.simulationStep = timed_step
            try:
                t0 = clock()
                if bare:
                    bare_steps(sim, frames * spf)
                else:
                    for c in controls:
                        backend.step(c, spf)
                total = clock() - t0
            finally:
                sim.simulationStep = real_step
        finally:
            backend.close()
        out += [total / frames, (total - inside[0]) / frames]
    return out[0], out[1], out[2], out[3]


def backend_only_rows(frames: int, seed: int, repeats: int, actions: str, clock: Clock) -> None:
    """The ``highway`` scenario's SUMO backend with its 4 agents against the bare loop: best of ``repeats``."""
    cfg = scenario("sumo", "ground_truth")
    best = [np.inf] * 4
    for _ in range(repeats):
        best = [min(b, x) for b, x in zip(best, backend_only(cfg, frames, seed, actions, clock), strict=True)]
    env_ms, env_own, bare_ms, bare_own = (1e3 * x for x in best)
    print("SumoBackend.step alone vs the bare libsumo loop, highway, 4 agents (ms per frame, best of the repeats)")
    print(f"{'':<10} {'frame':>8} {'own work':>9}  (own work: outside simulationStep)")
    print(f"{'backend':<10} {env_ms:8.3f} {env_own:9.3f}")
    print(f"{'bare':<10} {bare_ms:8.3f} {bare_own:9.3f}")
    print(f"ratio {env_ms / bare_ms:.3f}x; the backend's own work over the bare loop's: {env_own - bare_own:.3f} ms")


# ---------------------------------------------------------------------- per-stage breakdown
class StageTimer:
    """Exclusive wall time per stage: a timed call nested in another is subtracted from its parent."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = dict.fromkeys(STAGES, 0.0)
        self._stack: list[float] = []  # child time accumulated per open call
        self._patched: list[tuple[Any, str, Any]] = []  # module attributes to put back

    def wrap(self, obj: Any, method: str, stage: str) -> None:
        """Replace ``obj.method`` (an instance attribute over the class method, or a module function) by a timed one."""
        fn: Callable[..., Any] = getattr(obj, method)
        if isinstance(obj, types.ModuleType):
            self._patched.append((obj, method, fn))

        def timed(*args: Any, **kwargs: Any) -> Any:
            self._stack.append(0.0)
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                dt = time.perf_counter() - t0
                child = self._stack.pop()
                self.seconds[stage] += dt - child
                if self._stack:
                    self._stack[-1] += dt

        setattr(obj, method, timed)

    def restore(self) -> None:
        """Put back the module functions :meth:`wrap` replaced (instance attributes die with the env)."""
        for obj, method, fn in reversed(self._patched):
            setattr(obj, method, fn)
        self._patched.clear()

    def instrument(self, env: RefPtsParallelEnv) -> None:
        """Wrap the stage objects of a reset env (the pipeline builds per-episode stages on reset)."""
        p = env.pipeline
        self.wrap(env.backend, "step", "backend")
        for loc in p.localizers:
            self.wrap(loc, "estimate", "localize")
        # The frame detects every live agent in one batched call; detectors it cannot batch run their own
        # detect inside it (wrapped too: exclusive timing counts them once).
        self.wrap(p.detector_batch, "detect_all", "detect")
        for det in p.detectors:
            self.wrap(det, "detect", "detect")
            if hasattr(det, "detect_view"):
                self.wrap(det, "detect_view", "detect")
        for pol in p.policies:
            self.wrap(pol, "estimate_budget", "policy+encode")
            self.wrap(pol, "select", "policy+encode")
        self.wrap(p.codec, "encode", "policy+encode")
        for m in (
            "send",
            "send_payload",
            "set_scene",
            "deliver",
            "payload_deliveries",
            "frame_report",
            "recent_delivery_ratio",
        ):
            self.wrap(p.channel, m, "channel")
        # Send-only agents have no receiver, fusion or tracker (None).
        for rx in p.receivers:
            if rx is not None:
                self.wrap(rx, "accept_many", "decode")
        for fu in p.fusions:
            if fu is not None:
                self.wrap(fu, "fuse", "fusion")
        for tr in p.trackers:
            if tr is not None:
                self.wrap(tr, "update", "tracker")
        self.wrap(env.recorders, "observe", "metrics")
        # The env derives observations and infos from the record with these module functions.
        self.wrap(env_module, "observe", "observation")
        self.wrap(env_module, "agent_info", "observation")


@contextmanager
def _closing(env: RefPtsParallelEnv) -> Iterator[RefPtsParallelEnv]:
    try:
        yield env
    finally:
        env.close()


def timed_steps(env: RefPtsParallelEnv, timer: StageTimer, frames: int) -> tuple[float, int]:
    """Step ``env`` (reset, ``timer`` instrumented) with idle actions; seconds in ``step`` and frames run.

    The timer's wrappers are restored afterwards, also when a step raises.
    """
    total, n = 0.0, 0
    try:
        while n < frames and env.agents:
            act = dict.fromkeys(env.agents, 0)
            t0 = time.perf_counter()
            env.step(act)
            total += time.perf_counter() - t0
            n += 1
    finally:
        timer.restore()
    return total, n


def stage_breakdown(cfg: ScenarioConfig, frames: int, seed: int) -> tuple[dict[str, float], float, int]:
    """Per-stage milliseconds per frame, total ms per frame and frames of one timed run."""
    with _closing(parallel_env(cfg)) as env:
        env.reset(seed=seed)
        timer = StageTimer()
        timer.instrument(env)
        total, n = timed_steps(env, timer, frames)
    per = {k: 1e3 * v / n for k, v in timer.seconds.items()}
    return per, 1e3 * total / n, n


def print_breakdown(title: str, per: dict[str, float], total_ms: float, n: int) -> None:
    """One table: ms per frame and share of the env step, per stage, plus the unattributed rest."""
    print(f"\n{title} ({n} frames, exclusive ms per frame)")
    print(f"{'stage':<14} {'ms/frame':>9} {'share':>6}")
    for k in STAGES:
        print(f"{k:<14} {per[k]:9.3f} {100 * per[k] / total_ms:5.1f}%")
    rest = total_ms - sum(per.values())
    print(f"{'env glue':<14} {rest:9.3f} {100 * rest / total_ms:5.1f}%")
    print(f"{'total':<14} {total_ms:9.3f} {'':>6}  ({1e3 / total_ms:.1f} frames/s incl. timer overhead)")


def send_only_rows(frames: int, seed: int, repeats: int, actions: str, clock: Clock = time.perf_counter) -> None:
    """Section 3's SUMO pair: 4 full agents, then 1 ego + 3 send-only senders, each against the bare loop."""
    full = scenario("sumo", "full")
    run, bare, ratio = compare(full, frames, seed, repeats, actions, clock)
    print(_row(f"sumo full ({full.fusion.method}), 4 agents", run, bare, ratio))
    only = scenario("sumo", "full", **{"senders.role": "send_only"})
    run, bare, ratio = compare(only, frames, seed, repeats, actions, clock)
    print(_row("sumo full, 1 ego + 3 send-only", run, bare, ratio, "<= 1.50x"))


def main() -> None:
    """Print the env-vs-bare tables, the agent scaling and the full-pipeline stage breakdown."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=150, help="timed frames per SUMO run (5 Hz: 150 = 30 s)")
    ap.add_argument("--hw-frames", type=int, default=30, help="timed frames per highway-env run")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--actions", choices=("idle", "random"), default="idle")
    ap.add_argument("--quick", action="store_true", help="fewer frames and repeats, no 16-agent highway-env")
    ap.add_argument("--skip-highway-env", action="store_true")
    ap.add_argument("--send-only", action="store_true", help="only the full vs send-only senders rows (section 3)")
    ap.add_argument("--backend-only", action="store_true", help="only SumoBackend.step against the bare libsumo loop")
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall", help="wall time, or this process's CPU time")
    args = ap.parse_args()
    clock: Clock = time.perf_counter if args.clock == "wall" else time.process_time
    if args.quick:
        args.frames, args.hw_frames, args.repeats = 60, 10, 1
    f, hf, rep, seed, act = args.frames, args.hw_frames, args.repeats, args.seed, args.actions
    print(
        f"env_step benchmark: best of {rep}; {f} SUMO frames / {hf} highway-env frames per run; actions={act}; "
        f"clock={args.clock}"
    )
    print(
        "ratio = env time per frame / bare backend time for the same simulation steps (lower is better);\n"
        "f/s columns: best of the repeats; ratio: median over back-to-back (env, bare) pairs\n"
    )
    if args.backend_only:
        backend_only_rows(f, seed, rep, act, clock)
        return
    if args.send_only:
        print(HEADER)
        send_only_rows(f, seed, rep, act, clock)
        _send_only_breakdowns(f, seed)
        return
    print(HEADER)

    # 1. ground-truth pipeline, 4 agents (the scenario's own agents), both backends
    cfg = scenario("sumo", "ground_truth")
    run, bare, ratio = compare(cfg, f, seed, rep, act, clock)
    print(_row("sumo highway GT, 4 agents", run, bare, ratio, ">= 400 f/s and <= 2.00x"))
    if not args.skip_highway_env:
        cfg = scenario("highway_env", "ground_truth")
        run, bare, ratio = compare(cfg, hf, seed, rep, act, clock)
        print(_row("highway-env highway GT, 4 agents", run, bare, ratio, "<= 1.15x"))

    # 2. scaling with the number of agents
    print("\nscaling with agents (ground-truth pipeline)")
    print(HEADER)
    for n in (2, 4, 8, 16):
        cfg = scenario("sumo", "ground_truth", n)
        run, bare, ratio = compare(cfg, f, seed, rep, act, clock)
        print(_row(f"sumo GT, {n} agents", run, bare, ratio))
    if not args.skip_highway_env:
        for n in (2, 4, 8) if args.quick else (2, 4, 8, 16):
            cfg = scenario("highway_env", "ground_truth", n)
            run, bare, ratio = compare(cfg, hf, seed, rep, act, clock)
            print(_row(f"highway-env GT, {n} agents", run, bare, ratio))

    # 3. the whole pipeline on (default fusion), against the same bare backend
    print("\nfull pipeline (detectors, V2V, default fusion, tracker) against the bare backend")
    print(HEADER)
    send_only_rows(f, seed, rep, act, clock)
    cfg = scenario("sumo", "full", 8)
    run, bare, ratio = compare(cfg, f, seed, rep, act, clock)
    print(_row(f"sumo full ({cfg.fusion.method}), 8 agents", run, bare, ratio))
    if not args.skip_highway_env:
        cfg = scenario("highway_env", "full")
        run, bare, ratio = compare(cfg, hf, seed, rep, act, clock)
        print(_row(f"highway-env full ({cfg.fusion.method}), 4 ag.", run, bare, ratio))

    # 4. where the full pipeline's time goes
    _send_only_breakdowns(f, seed)


def _send_only_breakdowns(frames: int, seed: int) -> None:
    """Per-stage tables of the 4-full-agent case and of 1 ego + 3 send-only senders."""
    per, total, n = stage_breakdown(scenario("sumo", "full"), frames, seed)
    print_breakdown("per-stage time, sumo highway, full pipeline, 4 agents", per, total, n)
    per, total, n = stage_breakdown(scenario("sumo", "full", **{"senders.role": "send_only"}), frames, seed)
    print_breakdown("per-stage time, sumo highway, full pipeline, 1 ego + 3 send-only senders", per, total, n)


if __name__ == "__main__":
    main()
