"""Sweep throughput: jobs per second with 1 and 2 local workers, and with Ray on 2 CPUs.

The same small grid (occluded_stop, 2 fusions x 2 loss settings x seeds, short episodes) runs under
each executor from an empty output file; the figure is finished jobs per wall second, and the ratio
is against the 1-worker run measured in the same invocation. Ray is skipped when not installed;
its start-up (a local cluster) is timed apart from the jobs.

    python benchmarks/sweep.py [--jobs-per-point 4] [--seconds 4] [--no-ray]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from refpts_env.sweep import Axis, SweepSpec, run_sweep


def spec(seeds: int, seconds: float) -> SweepSpec:
    """The benchmark grid: 4 points x ``seeds`` jobs."""
    return SweepSpec(
        ("occluded_stop",),
        (
            Axis("fusion", ("none", "refpts")),
            Axis("comm.channel.loss", ({"model": "none"}, {"model": "bernoulli", "p_loss": 0.3})),
        ),
        {"duration_s": seconds},
        episodes=seeds,
    )


def timed(s: SweepSpec, workers: int, executor: str) -> tuple[float, int]:
    """Wall seconds and jobs of one run of ``s`` into a fresh file."""
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        rows = run_sweep(s, out=Path(d) / "rows.csv", workers=workers, executor=executor)
        return time.perf_counter() - t0, len({r["job_id"] for r in rows})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--jobs-per-point", type=int, default=4, help="seeds per grid point (4 points)")
    ap.add_argument("--seconds", type=float, default=4.0, help="episode length, s")
    ap.add_argument("--no-ray", action="store_true")
    args = ap.parse_args()
    s = spec(args.jobs_per_point, args.seconds)
    print(f"{len(s.jobs())} jobs of {args.seconds:g} s episodes (occluded_stop)\n")
    print(f"{'executor':<22} {'wall s':>7} {'jobs/s':>7} {'vs 1 worker':>12}")
    base = None
    for label, workers, executor in (("local, 1 worker", 1, "local"), ("local, 2 workers", 2, "local")):
        wall, n = timed(s, workers, executor)
        base = base or n / wall
        print(f"{label:<22} {wall:7.1f} {n / wall:7.2f} {n / wall / base:11.2f}x")
    if args.no_ray:
        return
    try:
        import ray
    except ImportError:
        print("ray, 2 CPUs: skipped (pip install '.[ray]')")
        return
    t0 = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    start = time.perf_counter() - t0
    wall, n = timed(s, 2, "ray")
    print(
        f"{'ray, 2 CPUs':<22} {wall:7.1f} {n / wall:7.2f} {n / wall / base:11.2f}x  (cluster start {start:.1f} s apart)"
    )
    ray.shutdown()


if __name__ == "__main__":
    main()
