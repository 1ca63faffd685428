"""Sweeps over any scenario fields: a grid of jobs, run locally or on Ray, appended as they finish, resumable.

A :class:`SweepSpec` is scenarios x axes (any scenario field by its dotted path, e.g.
``comm.channel.capacity_bps``, with a tuple of values) x seeds, plus fixed overrides. Every
(grid point, seed) is one :class:`Job` with a stable id (a hash of what it runs). Every job's
configuration is built and validated before the first one runs (:meth:`SweepSpec.validate`).

:func:`run_sweep` runs the jobs that the output file does not already hold, in worker processes
(``executor="local"``; libsumo allows one simulation per process) or as Ray tasks
(``executor="ray"``), and appends each job's rows to the CSV as soon as it finishes: an
interrupted sweep keeps what finished, and the same command run again runs only the rest. A
job's rows do not depend on which worker, executor or order ran it (each job builds its own env
from its own seed), so the finished file, sorted by job, is the same however it was produced.
"""

from __future__ import annotations

import csv
import hashlib
import itertools
import json
import math
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from refpts_env.config import ConfigError

#: Columns every sweep row gets beside the runner's: the job's id and index, and each axis value.
JOB_COLUMNS: tuple[str, ...] = ("job_id", "job")

#: Columns that measure time, not what the env computed (they differ between runs of the same job).
TIMING_COLUMNS: frozenset[str] = frozenset({"wall_s", "frames_per_s"})


@dataclass(frozen=True)
class Axis:
    """One swept field.

    Attributes:
        key: a scenario field by its dotted path (``comm.channel.capacity_bps``), or an alias the
            scenario loader knows (``fusion``, ``channel.capacity_bps``, ...).
        values: the values to try, in order.
    """

    key: str
    values: tuple[Any, ...]

    def __post_init__(self) -> None:
        if not self.key or not all(p.isidentifier() for p in self.key.replace("__", ".").split(".")):
            raise ConfigError(f"sweep axis key {self.key!r} is not a dotted field path")
        if not self.values:
            raise ConfigError(f"sweep axis {self.key}: no values")


@dataclass(frozen=True)
class Job:
    """One episode of one grid point.

    Attributes:
        index: position in the sweep (grid order, seeds innermost).
        scenario: scenario name or TOML path.
        point: the axis values of this grid point (key -> value).
        overrides: every scenario override of this job (fixed overrides, then the point's values).
        seed: the episode seed.
        policy: the named policy that drives the evaluated egos.
        sender_policy: the named policy that drives the senders.
    """

    index: int
    scenario: str
    point: Mapping[str, Any]
    overrides: Mapping[str, Any]
    seed: int
    policy: str
    sender_policy: str

    @property
    def job_id(self) -> str:
        """A stable id of what the job runs (scenario, overrides, seed, policy): 16 hex digits."""
        what = {"scenario": self.scenario, "overrides": self.overrides, "seed": self.seed, "policy": self.policy}
        if self.sender_policy != self.policy:
            what["sender_policy"] = self.sender_policy
        blob = json.dumps(what, sort_keys=True, default=repr)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class SweepSpec:
    """A grid of scenario settings.

    Attributes:
        scenarios: scenario names or TOML paths (an axis of their own).
        axes: the swept fields; the grid is their product (first axis outermost).
        variants: named bundles of overrides (an axis of their own, after the scenarios), for
            settings that are more than one field, e.g. ``{"adaptive": {"fusion": "refpts_vs",
            "comm.policy.kind": "adaptive"}}``; rows carry the name in ``variant``. Empty: none.
        fixed: overrides applied to every job (before the axis values).
        episodes: seeds per grid point: ``seed, seed + 1, ...``.
        seed: first seed (the same seeds at every grid point: paired comparisons).
        policy: named policy driving the evaluated egos (``"planner"`` or ``"oracle"``).
        sender_policy: named policy driving the senders (None: ``policy``). ``policy="planner",
            sender_policy="oracle"`` is the closed-loop studies' setting: the ego drives on its own
            tracks, the senders' traffic is the same whatever the ego's perception.
    """

    scenarios: tuple[str, ...]
    axes: tuple[Axis, ...] = ()
    fixed: Mapping[str, Any] = field(default_factory=dict)
    variants: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    episodes: int = 1
    seed: int = 0
    policy: str = "planner"
    sender_policy: str | None = None

    def __post_init__(self) -> None:
        if not self.scenarios:
            raise ConfigError("sweep: no scenario")
        if isinstance(self.episodes, bool) or not isinstance(self.episodes, int) or self.episodes < 1:
            raise ConfigError(f"sweep episodes must be an integer >= 1, got {self.episodes!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"sweep seed must be a non-negative integer, got {self.seed!r}")
        keys = [a.key for a in self.axes]
        if len(set(keys)) != len(keys):
            raise ConfigError(f"sweep axes must be distinct, got {keys}")
        if "variant" in keys:
            raise ConfigError("'variant' is the variants' column, not an axis key")

    def points(self) -> list[tuple[str, dict[str, Any]]]:
        """Every (scenario, point) of the grid, in order; a point holds the variant name and the axis values."""
        grid = itertools.product(*(a.values for a in self.axes))
        combos = [dict(zip((a.key for a in self.axes), vals, strict=True)) for vals in grid]
        variants = [{"variant": v} for v in self.variants] or [{}]
        return [(sc, {**v, **c}) for sc in self.scenarios for v in variants for c in combos]

    def overrides(self, point: Mapping[str, Any]) -> dict[str, Any]:
        """A point's scenario overrides: the fixed ones, its variant's, then its axis values."""
        variant = self.variants.get(point["variant"], {}) if "variant" in point else {}
        return {**self.fixed, **variant, **{k: v for k, v in point.items() if k != "variant"}}

    def jobs(self) -> list[Job]:
        """Every job: each grid point at each seed."""
        out = []
        for scenario, point in self.points():
            for k in range(self.episodes):
                overrides = self.overrides(point)
                senders = self.sender_policy or self.policy
                out.append(Job(len(out), scenario, point, overrides, self.seed + k, self.policy, senders))
        return out

    def validate(self) -> None:
        """Build every grid point's scenario config and check the policy name, before anything runs.

        Raises:
            ConfigError: naming the grid point and what is wrong with it.
        """
        from refpts_env.policies import registered_policies
        from refpts_env.scenario import load_scenario

        for name in {self.policy, self.sender_policy or self.policy}:
            if name not in registered_policies():
                installed = ", ".join(sorted(registered_policies()))
                raise ConfigError(f"sweep policy {name!r} is not installed; installed: {installed}")
        for scenario, point in self.points():
            try:
                load_scenario(scenario, **self.overrides(point))
            except ConfigError as e:
                where = ", ".join(f"{k}={v!r}" for k, v in point.items()) or "fixed overrides"
                raise ConfigError(f"{scenario} at {where}: {e}") from e


def run_job(job: Job) -> list[dict[str, Any]]:
    """Run one job in this process: its rows, tagged with the job id, index and axis values."""
    from refpts_env.env import parallel_env
    from refpts_env.rollout import rollout

    env = parallel_env(job.scenario, **job.overrides)
    egos = set(env.ego_agents)
    policies = {a: job.policy if a in egos else job.sender_policy for a in env.possible_agents}
    try:
        rows = rollout(env, policies, episodes=1, seed=job.seed)
    finally:
        env.close()
    tags: dict[str, Any] = {"job_id": job.job_id, "job": job.index, "scenario": env.cfg.name}
    if "variant" in job.point:
        tags["variant"] = job.point["variant"]
    for key, value in job.overrides.items():
        tags[key] = json.dumps(value, sort_keys=True) if isinstance(value, Mapping | list | tuple) else value
    return [{**tags, **r, "scenario": env.cfg.name} for r in rows]


# ---------------------------------------------------------------------- the row file


def _cell(text: str) -> Any:
    """A CSV cell back as a Python value: int, float (``nan``/``inf`` included), bool, or the string."""
    if text == "":
        return math.nan
    if text in ("True", "False"):
        return text == "True"
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


class RowStore:
    """A CSV file of sweep rows that grows one job at a time and survives interruption.

    Rows are appended and flushed as each job finishes. A row with a column the header lacks
    rewrites the file with the wider header (to a temporary file, then an atomic rename), so the
    file is always a valid CSV. A last line cut off by a crash is dropped on load (its job runs
    again).

    Args:
        path: the CSV file (created with its parent folders if missing).
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.header: list[str] = []
        self.rows: list[dict[str, str]] = []
        if self.path.is_file():
            self._load()

    def _load(self) -> None:
        with self.path.open(newline="") as f:
            lines = f.read().splitlines(keepends=True)
        if lines and not lines[-1].endswith("\n"):
            lines = lines[:-1]  # a row cut off mid-write
        reader = csv.DictReader(lines)
        self.header = list(reader.fieldnames or [])
        if self.header and self.header[: len(JOB_COLUMNS)] != list(JOB_COLUMNS):
            raise ConfigError(f"{self.path} is not a sweep file (its first columns are not {', '.join(JOB_COLUMNS)})")
        self.rows = [r for r in reader if r.get("job_id")]
        self._rewrite()  # drop a cut-off line so later appends start on a fresh line

    def done_ids(self) -> set[str]:
        """Ids of the jobs whose rows the file holds."""
        return {r["job_id"] for r in self.rows}

    def _rewrite(self) -> None:
        if not self.header:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(self.path.name + ".tmp")
        with tmp.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.header, restval="")
            w.writeheader()
            w.writerows(self.rows)
            f.flush()
            os.fsync(f.fileno())
        tmp.replace(self.path)

    def append(self, rows: Sequence[Mapping[str, Any]]) -> None:
        """Add one job's rows (widening the header when they bring new columns)."""
        text = [{k: _text(v) for k, v in r.items()} for r in rows]
        new = [k for r in text for k in r if k not in self.header]
        self.rows.extend(text)
        if new or not self.path.is_file():
            for k in new:
                if k not in self.header:
                    self.header.append(k)
            if self.header[: len(JOB_COLUMNS)] != list(JOB_COLUMNS):
                self.header = [*JOB_COLUMNS, *(k for k in self.header if k not in JOB_COLUMNS)]
            self._rewrite()
            return
        with self.path.open("a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.header, restval="").writerows(text)
            f.flush()
            os.fsync(f.fileno())

    def sort(self) -> None:
        """Order the rows by job index (the grid order), whatever order the jobs finished in."""
        self.rows.sort(key=lambda r: int(r["job"]))
        self._rewrite()

    def records(self) -> list[dict[str, Any]]:
        """The rows with their cells parsed back (numbers as numbers, empty cells as NaN)."""
        return [{k: _cell(v) for k, v in r.items()} for r in self.rows]


def _text(v: Any) -> str:
    if isinstance(v, float):
        return repr(v)  # exact round trip (repr, not a rounded format)
    if isinstance(v, Mapping | list | tuple):
        return json.dumps(v, sort_keys=True)
    return str(v)


# ---------------------------------------------------------------------- executors


def _run_local(jobs: Sequence[Job], workers: int, sink: Callable[[list[dict[str, Any]]], None]) -> None:
    if workers <= 1:
        for job in jobs:
            sink(run_job(job))
        return
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    # Fresh interpreters (spawn): no simulator state inherited from this process.
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))
    try:
        pending = {pool.submit(run_job, j) for j in jobs}
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                sink(fut.result())
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


def _run_ray(jobs: Sequence[Job], workers: int, sink: Callable[[list[dict[str, Any]]], None]) -> None:
    try:
        import ray
    except ImportError as e:
        raise ConfigError("executor 'ray' needs Ray: pip install 'refpts-env[ray]'") from e
    if not ray.is_initialized():
        ray.init(num_cpus=max(workers, 1), include_dashboard=False, log_to_driver=False)
    task = ray.remote(num_cpus=1)(run_job)
    pending = [task.remote(j) for j in jobs]
    try:
        while pending:
            finished, pending = ray.wait(pending, num_returns=1)
            sink(ray.get(finished[0]))
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)


EXECUTORS: Mapping[str, Callable[[Sequence[Job], int, Callable[[list[dict[str, Any]]], None]], None]] = {
    "local": _run_local,
    "ray": _run_ray,
}


def run_sweep(
    spec: SweepSpec,
    out: str | os.PathLike[str] | None = None,
    workers: int = 1,
    executor: str = "local",
    on_job: Callable[[int, int], None] | None = None,
) -> list[dict[str, Any]]:
    """Validate the grid, run the jobs the output does not hold yet, append their rows as they finish.

    Args:
        spec: the grid.
        out: the CSV file of rows (resumed if it exists; None = keep rows in memory only).
        workers: local worker processes, or Ray CPUs (1 = run in this process, one job after another).
        executor: ``"local"`` or ``"ray"``.
        on_job: called as ``on_job(done, total)`` after each finished job (e.g. a progress bar).

    Returns:
        Every row of the sweep (the file's, resumed ones included), sorted by job.

    Raises:
        ConfigError: an invalid grid point, policy or executor (before any job runs).
        KeyboardInterrupt: passed on after the finished jobs' rows are safely written.
    """
    if executor not in EXECUTORS:
        raise ConfigError(f"executor must be one of {', '.join(EXECUTORS)}; got {executor!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"workers must be an integer >= 1, got {workers!r}")
    spec.validate()
    jobs = spec.jobs()
    store = RowStore(out) if out is not None else None
    done = store.done_ids() if store else set()
    todo = [j for j in jobs if j.job_id not in done]
    memory: list[dict[str, Any]] = []
    count = len(jobs) - len(todo)

    def sink(rows: list[dict[str, Any]]) -> None:
        nonlocal count
        if store is not None:
            store.append(rows)
        else:
            memory.extend(rows)
        count += 1
        if on_job is not None:
            on_job(count, len(jobs))

    EXECUTORS[executor](todo, workers, sink)
    if store is None:
        return sorted(memory, key=lambda r: int(r["job"]))
    store.sort()
    return store.records()


def summarize(rows: Iterable[Mapping[str, Any]], keys: Sequence[str]) -> list[dict[str, Any]]:
    """Mean of every numeric column per group of ``keys`` (NaN ignored), with the group's row count.

    Args:
        rows: sweep rows.
        keys: the grouping columns (e.g. the axis keys).
    """
    groups: dict[tuple, list[Mapping[str, Any]]] = {}
    for r in rows:
        groups.setdefault(tuple(r.get(k) for k in keys), []).append(r)
    out = []
    for g, rs in groups.items():
        s: dict[str, Any] = {**dict(zip(keys, g, strict=True)), "episodes": len(rs)}
        cols = dict.fromkeys(k for r in rs for k in r)
        for k in cols:
            if k in s or k in JOB_COLUMNS or k in ("seed", "episode"):
                continue
            vals = [r.get(k) for r in rs]
            nums = [float(v) for v in vals if isinstance(v, int | float) and not isinstance(v, bool)]
            if len(nums) == len(vals):
                finite = [v for v in nums if not math.isnan(v)]
                s[k] = sum(finite) / len(finite) if finite else math.nan
        out.append(s)
    return out


__all__ = [
    "EXECUTORS",
    "JOB_COLUMNS",
    "TIMING_COLUMNS",
    "Axis",
    "Job",
    "RowStore",
    "SweepSpec",
    "run_job",
    "run_sweep",
    "summarize",
]
