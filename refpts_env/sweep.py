"""Sweeps over channel bandwidth and packet loss, locally (processes) or on Ray.

Each grid point (fusion method, capacity, loss) runs its episodes in its own process
(libsumo allows one simulation per process), so points are independent and the result
does not depend on how many workers ran them.
"""

from __future__ import annotations

import itertools
import math
from collections import defaultdict
from collections.abc import Mapping
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class SweepSpec:
    """A grid of channel settings.

    Attributes:
        scenario: scenario name or path.
        capacities_bps: channel capacities to try, bit/s.
        loss_probs: i.i.d. packet loss probabilities to try (0 = no loss model).
        fusions: fusion methods to compare.
        episodes: episodes per grid point.
        seed: first episode seed (the same seeds at every grid point).
        policy: ``"planner"`` or ``"oracle"``.
        overrides: further scenario overrides applied everywhere.
    """

    scenario: str
    capacities_bps: tuple[float, ...] = (3e5, 1e6, 6e6)
    loss_probs: tuple[float, ...] = (0.0, 0.1, 0.3)
    fusions: tuple[str, ...] = ("none", "refpts", "refpts_v")
    episodes: int = 2
    seed: int = 0
    policy: str = "planner"
    overrides: Mapping[str, Any] = field(default_factory=dict)

    def points(self) -> list[dict[str, Any]]:
        """The grid points, in a fixed order."""
        return [
            {"fusion": f, "capacity_bps": c, "p_loss": p}
            for f, c, p in itertools.product(self.fusions, self.capacities_bps, self.loss_probs)
        ]


def run_point(spec: SweepSpec, point: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Run one grid point's episodes and return its rows (tagged with the point)."""
    from refpts_env.env import parallel_env
    from refpts_env.rollout import rollout

    loss = {"model": "bernoulli", "p_loss": point["p_loss"]} if point["p_loss"] > 0 else {"model": "none"}
    env = parallel_env(
        spec.scenario,
        **spec.overrides,
        fusion=point["fusion"],
        **{"comm.channel.capacity_bps": point["capacity_bps"], "comm.channel.loss": loss},
    )
    try:
        rows = rollout(env, spec.policy, episodes=spec.episodes, seed=spec.seed)
    finally:
        env.close()
    for r in rows:
        r.update(point)
    return rows


def run_sweep(spec: SweepSpec, workers: int = 1, use_ray: bool = False) -> list[dict[str, Any]]:
    """Run every grid point; rows come back in grid order whatever the parallelism.

    Args:
        spec: the grid.
        workers: local worker processes (1 = run in this process, one point after another).
        use_ray: submit each point as a Ray task instead (``ray.init()`` must reach a cluster,
            or starts a local one).
    """
    points = spec.points()
    if use_ray:
        import ray

        if not ray.is_initialized():
            ray.init()
        task = ray.remote(run_point)
        results = ray.get([task.remote(spec, p) for p in points])
    elif workers > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            results = list(pool.map(run_point, [spec] * len(points), points))
    else:
        results = [run_point(spec, p) for p in points]
    return [r for rows in results for r in rows]


def summarize(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Mean of every numeric metric per (fusion, capacity, loss) point."""
    groups: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        groups[(r["fusion"], r["capacity_bps"], r["p_loss"])].append(r)
    out = []
    for (fusion, cap, p), rs in groups.items():
        s: dict[str, Any] = {"fusion": fusion, "capacity_bps": cap, "p_loss": p, "episodes": len(rs)}
        for k in rs[0]:
            vals = [r[k] for r in rs if isinstance(r.get(k), (int, float)) and not isinstance(r.get(k), bool)]
            if k not in s and len(vals) == len(rs):
                finite = [v for v in vals if not math.isnan(v)]
                s[k] = sum(finite) / len(finite) if finite else float("nan")
        out.append(s)
    return out
