"""Detector speed: time per agent-frame on a synthetic 4-lane highway with 100 vehicles.

Also all agents of a frame at once: each agent's ``Detector.detect`` in turn against one
``DetectorBatch.detect_all`` (bit-identical results), on the SUMO highway scenario's four sensors.

Run: ``python benchmarks/perception.py [--sumo] [--only-all]``. Other benchmarks may import
:func:`synthetic_highway` and :func:`detector_time_per_agent_frame`.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

from refpts_env.perception import PROFILES, Detector, ground_truth_in_frame
from refpts_env.perception.batch import DetectorBatch
from refpts_env.types import AgentStates, ObjectClass, WorldState


def synthetic_highway(
    n_vehicles: int = 100, n_agents: int = 4, length_m: float = 1000.0, seed: int = 0, lanes: int = 4
) -> WorldState:
    """A straight ``lanes``-lane highway along +x with ``n_vehicles`` (15 % trucks); agents are the first rows."""
    rng = np.random.default_rng(seed)
    lane = rng.integers(0, lanes, n_vehicles)
    x = np.sort(rng.uniform(0.0, length_m, n_vehicles))
    # Agents in the middle of the road so their range circles are full.
    mid = np.argsort(np.abs(x - length_m / 2))[:n_agents]
    order = np.concatenate([mid, np.setdiff1d(np.arange(n_vehicles), mid)])
    lane, x = lane[order], x[order]
    truck = rng.random(n_vehicles) < 0.15
    truck[:n_agents] = False
    size = np.where(truck[:, None], [12.0, 2.5, 3.6], [4.6, 1.85, 1.6])
    pos = np.stack([x, 3.5 * lane + rng.normal(0, 0.2, n_vehicles), size[:, 2] / 2], axis=1)
    speed = rng.uniform(20.0, 33.0, n_vehicles)
    yaw = rng.normal(0.0, 0.01, n_vehicles)
    vel = np.stack([speed * np.cos(yaw), speed * np.sin(yaw)], axis=1)
    a = n_agents
    agents = AgentStates(
        present=np.ones(a, bool),
        lane_index=lane[:a],
        num_lanes=np.full(a, lanes),
        lane_width=np.full(a, 3.5),
        lateral_offset=np.zeros(a),
        heading_error=yaw[:a],
        on_road=np.ones(a, bool),
        collided=np.zeros(a, bool),
        odometer=np.zeros(a),
        dist_to_junction=np.full(a, np.inf),
        route_done=np.zeros(a, bool),
        speed_limit=np.full(a, 33.0),
    )
    return WorldState(
        time=0.0,
        ids=np.arange(n_vehicles, dtype=np.int64) + 100,
        cls=np.where(truck, ObjectClass.TRUCK, ObjectClass.CAR).astype(np.int16),
        pos=pos,
        yaw=yaw,
        vel=vel,
        size=size,
        is_agent=np.arange(n_vehicles) < a,
        agent_rows=np.arange(a),
        agents=agents,
    )


def detector_time_per_agent_frame(profile: str, world: WorldState, frames: int = 300, seed: int = 0) -> float:
    """Best-of-5 mean seconds per ``detect`` call (all agents, ``frames`` frames each).

    The minimum over repetitions is the least disturbed by other processes on a shared machine.
    """
    det = Detector(PROFILES[profile])
    rng = np.random.default_rng(seed)
    n_agents = world.agent_rows.shape[0]
    reps = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(frames):
            for a in range(n_agents):
                det.detect(world, a, rng)
        reps.append((time.perf_counter() - t0) / (frames * n_agents))
    return float(np.min(reps))


#: The detectors of the ``highway`` scenario's four agents (issue 13's "detect 4 agents").
HIGHWAY_PROFILES = ("lidar_short", "camera_mono", "lidar_long", "radar")


def detect_all_times(world: WorldState, dets: list[Detector] | None = None, inner: int = 100) -> tuple[float, float]:
    """Best-of-7 mean seconds per frame for all agents: (each ``detect`` in turn, one ``detect_all``).

    ``dets`` (detector ``a`` for possible agent ``a``) default to :data:`HIGHWAY_PROFILES`. Both run in
    this process on the same world, alternating repetitions (A/B on a shared machine); each agent has its
    own stream, as in the pipeline.
    """
    dets = dets if dets is not None else [Detector(PROFILES[p]) for p in HIGHWAY_PROFILES]
    batch = DetectorBatch(dets)
    agents = list(range(len(dets)))
    rngs = [np.random.default_rng(a) for a in agents]

    def seq() -> None:
        for a in agents:
            dets[a].detect(world, a, rngs[a])

    def bat() -> None:
        batch.detect_all(world, agents, rngs)

    best = [np.inf, np.inf]
    for _ in range(7):
        for k, fn in enumerate((seq, bat)):
            fn()
            t0 = time.perf_counter()
            for _ in range(inner):
                fn()
            best[k] = min(best[k], (time.perf_counter() - t0) / inner)
    return float(best[0]), float(best[1])


def with_buildings(world: WorldState) -> WorldState:
    """``world`` with four 30 x 20 m buildings beside the road near the agents (static occluders)."""
    x0 = float(world.pos[0, 0])
    occ = tuple(
        np.array([[x, y], [x + 30.0, y], [x + 30.0, y + 20.0], [x, y + 20.0]])
        for x, y in ((x0 - 60.0, 16.0), (x0 + 20.0, 16.0), (x0 - 40.0, -26.0), (x0 + 40.0, -26.0))
    )
    return replace(world, occluders=occ)


def sumo_highway() -> tuple[WorldState, list[Detector]]:
    """The world and detectors of ``benchmarks/scale.py::per_call``: SUMO ``highway``, full pipeline, 5 idle steps."""
    from env_step import scenario

    from refpts_env.env import parallel_env

    env = parallel_env(scenario("sumo", "full"))
    try:
        env.reset(seed=0)
        for _ in range(5):
            env.step(dict.fromkeys(env.agents, 0))
        return env.world, list(env.pipeline.detectors)
    finally:
        env.close()


def numpy_call_overhead() -> float:
    """Seconds per small numpy ufunc call on this machine (the unit the detector's cost is made of)."""
    a = np.ones(30)
    best = np.inf
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(20000):
            np.multiply(a, a)
        best = min(best, (time.perf_counter() - t0) / 20000)
    return float(best)


def main(argv: list[str] | None = None) -> None:
    """Print the figures; ``--sumo`` adds the 4-agent A/B on scale.py's SUMO world (needs SUMO)."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sumo", action="store_true", help="also time detect_all on the SUMO highway world")
    ap.add_argument("--only-all", action="store_true", help="only the 4-agent detect vs detect_all figures")
    args = ap.parse_args(argv)
    if not args.only_all:
        per_profile()
    world = synthetic_highway()
    cases = [("synthetic highway", world, None), ("synthetic highway + buildings", with_buildings(world), None)]
    if args.sumo:
        sw, sd = sumo_highway()
        cases.append((f"SUMO highway ({len(sw)} vehicles, scale.py per_call)", sw, sd))
    for label, w, dets in cases:
        seq, bat = detect_all_times(w, dets)
        names = ", ".join(d.cfg.model_id for d in dets) if dets else ", ".join(HIGHWAY_PROFILES)
        print(
            f"4 agents ({names}), {label}: each detect {1e6 * seq:.0f} us, "
            f"detect_all {1e6 * bat:.0f} us ({seq / bat:.2f}x)"
        )


def per_profile() -> None:
    """Time per agent-frame of each profile on the synthetic highway."""
    print(f"numpy small-call overhead: {1e6 * numpy_call_overhead():.2f} us")
    world = synthetic_highway()
    in_range = [len(ground_truth_in_frame(world, a, 120.0)) for a in range(4)]
    print(f"synthetic highway: {len(world)} vehicles, 4 lanes; objects within 120 m of each agent: {in_range}")
    t0 = time.perf_counter()
    for _ in range(1000):
        ground_truth_in_frame(world, 0, 120.0)
    print(f"{'ground_truth_in_frame':24s} {1e3 * (time.perf_counter() - t0) / 1000:.3f} ms per agent-frame")
    for name in ("perfect", "gt", "gt_fp30", "adversarial_ghost", "lidar_long", "lidar_short", "camera_mono", "radar"):
        t = detector_time_per_agent_frame(name, world)
        print(f"{name:24s} {1e3 * t:.3f} ms per agent-frame (target < 0.2 ms)")


if __name__ == "__main__":
    main()
