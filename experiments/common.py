"""Shared helpers of the study scripts: run episodes in worker processes, aggregate, print, plot.

A study builds a list of :class:`Job` (scenario config + label + seed), runs them with
:func:`run_jobs` (one env per process, libsumo allows one simulation per process), and prints
:func:`table` of mean +- standard error over episodes. :func:`bar_plot` writes a PNG when
matplotlib is installed and silently skips otherwise.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from refpts_env.env import RefPtsParallelEnv
from refpts_env.rollout import rollout
from refpts_env.scenario import ScenarioConfig, load_scenario

#: Tracking metrics as (row key, column title, format).
TRACK_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("track_amota", "AMOTA", ".3f"),
    ("track_amotp_m", "AMOTP (m)", ".3f"),
    ("track_recall", "Recall", ".3f"),
    ("track_ids", "IDS", ".1f"),
)


@dataclass(frozen=True)
class Job:
    """One episode to run.

    Attributes:
        group: labels of the table row this episode belongs to (e.g. scenario, variant).
        cfg: the complete scenario configuration.
        seed: episode seed.
        evaluate_planning: also compute the planning metrics (costs one oracle call per frame).
        driver: who drives every vehicle: ``"oracle"`` (the planner on ground truth: the same
            trajectories whatever the fusion variant, so perception is compared on identical
            scenes) or ``"planner"`` (closed loop on each agent's own tracks).
    """

    group: tuple[str, ...]
    cfg: ScenarioConfig
    seed: int
    evaluate_planning: bool = False
    driver: str = "planner"


def scenario_with_senders(name: str | ScenarioConfig, detector: str | None = None, **overrides: Any) -> ScenarioConfig:
    """A scenario config with overrides, optionally every sender's detector replaced by ``detector``."""
    cfg = load_scenario(name, **overrides)
    if detector is None:
        return cfg
    agents = tuple(replace(a, detector=detector) if a.role == "sender" else a for a in cfg.agents)
    return replace(cfg, agents=agents)


def run_episode(job: Job) -> list[dict[str, Any]]:
    """Run one episode (``job.driver`` drives every agent); the rows, tagged with the job's group.

    The rows carry every recorder's metrics (tracking, detection, safety, communication, the
    ego's fusion counters ``fusion_<stat>`` and ``fusion_<stat>_per_frame``, planning).
    """
    env = RefPtsParallelEnv(job.cfg)
    try:
        rows = rollout(env, job.driver, 1, job.seed, evaluate_planning=job.evaluate_planning)
    finally:
        env.close()
    for row in rows:
        row["group"] = job.group
    return rows


def run_jobs(
    jobs: Sequence[Job],
    workers: int = 2,
    fn: Callable[[Job], list[dict[str, Any]]] = run_episode,
    verbose: bool = True,
) -> list[dict[str, Any]]:
    """Run ``jobs`` in at most ``workers`` processes (each process one env at a time); rows in job order."""
    t0 = time.perf_counter()
    workers = max(1, min(int(workers), 2, len(jobs)))
    out: list[dict[str, Any]] = []
    if workers == 1:
        results: Iterable[list[dict[str, Any]]] = map(fn, jobs)
    else:
        ctx = mp.get_context("spawn")  # fresh interpreters: no simulator state inherited
        pool = ctx.Pool(workers, maxtasksperchild=20)
        results = pool.imap(fn, jobs, chunksize=1)
    try:
        for k, rows in enumerate(results, 1):
            out.extend(rows)
            if verbose and (k % max(1, len(jobs) // 10) == 0 or k == len(jobs)):
                print(f"  {k}/{len(jobs)} episodes, {time.perf_counter() - t0:.0f} s", flush=True)
    finally:
        if workers > 1:
            pool.close()
            pool.join()
    return out


def mean_se(values: Iterable[float]) -> tuple[float, float, int]:
    """Mean, standard error of the mean (ddof 1; NaN for one value), and count, ignoring NaN."""
    a = np.asarray([v for v in values if v is not None], dtype=np.float64)
    a = a[np.isfinite(a)]
    n = int(a.size)
    if n == 0:
        return math.nan, math.nan, 0
    se = float(a.std(ddof=1) / math.sqrt(n)) if n > 1 else math.nan
    return float(a.mean()), se, n


def aggregate(
    rows: Sequence[Mapping[str, Any]], keys: Sequence[str]
) -> dict[tuple[str, ...], dict[str, tuple[float, float, int]]]:
    """Per group (in first-seen order), ``key -> (mean, se, n)``."""
    groups: dict[tuple[str, ...], list[Mapping[str, Any]]] = {}
    for r in rows:
        groups.setdefault(tuple(r["group"]), []).append(r)
    return {g: {k: mean_se(r.get(k, math.nan) for r in rs) for k in keys} for g, rs in groups.items()}


def table(
    rows: Sequence[Mapping[str, Any]],
    group_titles: Sequence[str],
    columns: Sequence[tuple[str, str, str]],
) -> str:
    """A Markdown table: one line per group, ``mean ± se`` per column."""
    agg = aggregate(rows, [c[0] for c in columns])
    head = [*group_titles, *(c[1] for c in columns)]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    for g, vals in agg.items():
        cells = list(g)
        for key, _, fmt in columns:
            m, se, _ = vals[key]
            cells.append("n/a" if math.isnan(m) else f"{m:{fmt}}" + ("" if math.isnan(se) else f" ± {se:{fmt}}"))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def bar_plot(
    rows: Sequence[Mapping[str, Any]],
    metrics: Sequence[tuple[str, str]],
    path: str | Path,
    title: str = "",
) -> Path | None:
    """Grouped bars (mean ± se) of ``metrics`` (key, title) for each group; PNG at ``path``.

    Groups with two labels are drawn as one subplot row per metric with the first label on the x
    axis and the second as bar series. Returns the path, or None when matplotlib is missing.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # plotting is optional
        return None
    agg = aggregate(rows, [m[0] for m in metrics])
    groups = list(agg)
    xs = list(dict.fromkeys(g[0] for g in groups))
    series = list(dict.fromkeys(g[1:] for g in groups))
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 3.6), squeeze=False)
    width = 0.8 / max(len(series), 1)
    for ax, (key, mtitle) in zip(axes[0], metrics, strict=True):
        for k, s in enumerate(series):
            mean = [agg.get((x, *s), {}).get(key, (math.nan, math.nan, 0))[0] for x in xs]
            err = [agg.get((x, *s), {}).get(key, (math.nan, math.nan, 0))[1] for x in xs]
            err = [0.0 if math.isnan(e) else e for e in err]
            pos = np.arange(len(xs)) + (k - (len(series) - 1) / 2) * width
            ax.bar(pos, mean, width, yerr=err, capsize=2, label=" ".join(s) or None)
        ax.set_xticks(np.arange(len(xs)), xs, rotation=15)
        ax.set_title(mtitle)
        ax.grid(axis="y", alpha=0.3)
    if len(series) > 1:
        axes[0][-1].legend(fontsize=7, loc="lower right")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def add_list_argument(
    ap: argparse.ArgumentParser, flag: str, default: Sequence[str], choices: Sequence[str] | None = None, help: str = ""
) -> None:
    """A list option every study spells the same way: ``--x a b``, ``--x a,b`` or ``--x a,b c`` all work."""

    def _split(values: Sequence[str]) -> list[str]:
        out = [v for text in values for v in text.split(",") if v]
        bad = [v for v in out if choices is not None and v not in choices]
        if bad:
            ap.error(f"{flag}: unknown value {bad[0]!r}; choose from {', '.join(choices or ())}")
        return out

    ap.add_argument(flag, nargs="+", default=list(default), help=f"{help} (space- or comma-separated)".strip())
    ap.set_defaults(**{f"_split_{flag.lstrip('-').replace('-', '_')}": _split})


def parse_study_args(ap: argparse.ArgumentParser) -> argparse.Namespace:
    """``ap.parse_args()`` with the :func:`add_list_argument` lists split on commas and checked."""
    args = ap.parse_args()
    for key in [k for k in vars(args) if k.startswith("_split_")]:
        name = key[len("_split_") :]
        setattr(args, name, getattr(args, key)(getattr(args, name)))
        delattr(args, key)
    return args


def add_driver_argument(ap: argparse.ArgumentParser) -> None:
    """The ``--driver`` option shared by the perception studies (see :attr:`Job.driver`)."""
    ap.add_argument(
        "--driver",
        default="oracle",
        choices=("oracle", "planner"),
        help="who drives: oracle = identical trajectories for every variant (a paired comparison); "
        "planner = closed loop on each agent's own tracks",
    )
