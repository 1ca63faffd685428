"""Command line: ``refpts-env demo | run | render | benchmark | sweep | scenarios``.

A configuration error or a bad argument prints one line (``refpts-env: error: ...``) and exits
with status 2; an interrupted command exits with 130 after saying what it kept.
"""

from __future__ import annotations

import argparse
import csv
import math
import re
import sys
from collections.abc import Sequence
from typing import Any, NoReturn

from refpts_env import __version__
from refpts_env.backends import BACKENDS
from refpts_env.config import ConfigError
from refpts_env.fusion.config import METHODS
from refpts_env.scenario import BUILTIN_SCENARIOS

_DEMO_COLUMNS = (
    "agent",
    "role",
    "frames",
    "return",
    "track_amota",
    "track_recall",
    "track_ids",
    "det_recall",
    "comm_bytes_per_frame_rx",
    "comm_bytes_per_frame_tx",
    "collisions",
    "progress_m",
    "plan_l2_oracle_avg_3s_m",
)

_SWEEP_COLUMNS = (
    "episodes",
    "track_amota",
    "track_recall",
    "collisions",
    "plan_l2_oracle_3s_m",
    "comm_bytes_per_frame_rx",
    "comm_delivery_ratio",
)


class UsageError(Exception):
    """A bad command-line argument (printed as one line, exit status 2)."""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``refpts-env: error: <what>`` and status 2 (no usage dump)."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{message} (see {self.prog} --help)")


_EPILOGS = {
    "run": """examples:
  refpts-env run --scenario intersection --fusion refpts --episodes 5 --out rows.csv
  refpts-env run --scenario highway --backend highway_env --policy oracle --set duration_s=20""",
    "render": """examples:
  refpts-env render --scenario occluded_stop --seed 7 --out episode.gif
  refpts-env render --scenario intersection --out frame.png --frame 40 --view-m 120""",
    "benchmark": """examples:
  refpts-env benchmark --scenario occluded_stop --fusion refpts_v --episodes 10
  refpts-env benchmark --policies planner,oracle,my_pkg.planners:factory --out out/bench

Each policy drives the evaluated egos on the same seeds (paired); the senders run --others. A policy
is a registered name (planner, oracle) or package.module:factory with factory(cfg, agent) -> policy.
The table shows mean ± s.e. per metric and the paired difference [95 % CI] against the first policy.""",
    "sweep": """examples:
  refpts-env sweep --scenario occluded_stop --fusions none,refpts \\
      --axis comm.channel.capacity_bps=1e4,1e5,1e6,1e7 --axis comm.channel.latency_s=0,0.1,0.3 \\
      --episodes 5 --workers 2 --out out/sweep.csv
  refpts-env sweep --scenario intersection --capacity 3e5,6e6 --loss 0,0.3 --out out/loss.csv
  refpts-env sweep ... --executor ray            # each job a Ray task (pip install '.[ray]')

Every job's configuration is validated before the first runs. Rows are appended to --out as
each job finishes; running the same command again skips the finished jobs; Ctrl-C keeps them.
Axis values are TOML values (numbers, strings, true/false, inline tables {model = "bernoulli"});
commas inside brackets or quotes do not split values.""",
}


def format_table(rows: Sequence[dict[str, Any]], columns: Sequence[str]) -> str:
    """Rows as a fixed-width text table (missing values shown as '-')."""
    cols = [c for c in columns if any(c in r for r in rows)]

    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return "nan" if math.isnan(v) else f"{v:.3f}" if abs(v) < 1e4 else f"{v:.3g}"
        return str(v)

    cells = [[fmt(r.get(c, "-")) for c in cols] for r in rows]
    widths = [max(len(c), *(len(row[k]) for row in cells)) for k, c in enumerate(cols)]
    lines = ["  ".join(c.rjust(w) for c, w in zip(cols, widths, strict=True))]
    lines += ["  ".join(v.rjust(w) for v, w in zip(row, widths, strict=True)) for row in cells]
    return "\n".join(lines)


def parse_value(text: str) -> Any:
    """A command-line value as TOML (``1e6``, ``true``, ``"x"``, ``{model = "bernoulli"}``), else the text itself."""
    import tomllib

    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def split_values(text: str) -> list[str]:
    """Split ``a,b,{x = 1, y = 2},"c,d"`` at the commas that are outside brackets and quotes."""
    out, depth, quote, cur = [], 0, "", []
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append("".join(cur).strip())
            cur = []
            continue
        cur.append(ch)
    out.append("".join(cur).strip())
    if any(v == "" for v in out):
        raise UsageError(f"empty value in {text!r}")
    return out


def _key_value(item: str, what: str) -> tuple[str, str]:
    key, sep, value = item.partition("=")
    if not sep or not key.strip() or not value.strip():
        raise UsageError(f"{what} takes KEY=VALUE, got {item!r}")
    return key.strip(), value.strip()


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    ov: dict[str, Any] = {}
    if getattr(args, "backend", None):
        ov["backend"] = args.backend
    if getattr(args, "fusion", None):
        ov["fusion"] = args.fusion
    if getattr(args, "seconds", None):
        ov["duration_s"] = args.seconds
    ov["control.action"] = "continuous"  # the rule planner's own interface
    for item in getattr(args, "set", None) or []:
        key, value = _key_value(item, "--set")
        ov[key] = parse_value(value)
    return ov


def _progress(total: int, label: str, args: argparse.Namespace) -> Any:
    from refpts_env.progress import Progress

    return Progress(total, label, enabled=not getattr(args, "quiet", False))


def _run(args: argparse.Namespace, per_agent: bool) -> list[dict[str, Any]]:
    from refpts_env.env import parallel_env
    from refpts_env.rollout import rollout

    env = parallel_env(args.scenario, **_overrides(args))
    bar = _progress(args.episodes, "episodes", args) if args.episodes > 1 else None
    rows: list[dict[str, Any]] = []
    try:
        for ep in range(args.episodes):  # one episode per call: the bar moves per episode
            part = rollout(env, args.policy, episodes=1, seed=args.seed + ep, all_agents=per_agent)
            rows += [{**r, "episode": ep} for r in part]
            if bar:
                bar.update()
    finally:
        env.close()
        if bar:
            bar.close()
    return rows


def cmd_demo(args: argparse.Namespace) -> int:
    """Run one short episode with the rule planner and print a per-agent summary."""
    args.episodes = 1
    args.policy = "planner"
    rows = _run(args, per_agent=True)
    r0 = rows[0]
    print(
        f"scenario {r0['scenario']} on {r0['backend']}, fusion {r0['fusion']}, seed {args.seed}: "
        f"{r0['frames']} frames at {r0['frames_per_s']:.0f} frames/s"
    )
    print(format_table(rows, _DEMO_COLUMNS))
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    """Run episodes and print (and optionally write) one row per episode and ego."""
    rows = _run(args, per_agent=False)
    cols = args.columns.split(",") if args.columns else ("episode", *_DEMO_COLUMNS)
    print(format_table(rows, cols))
    if args.out:
        _write_csv(rows, args.out)
        print(f"wrote {len(rows)} rows to {args.out}")
    return 0


def _write_csv(rows: Sequence[dict[str, Any]], path: str) -> None:
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)


def cmd_render(args: argparse.Namespace) -> int:
    """Drive an episode with the planner and write the ego's bird's-eye view to GIF/MP4 (or a PNG frame)."""
    from refpts_env.env import parallel_env
    from refpts_env.render import render_frame, save_animation
    from refpts_env.rollout import rollout

    env = parallel_env(args.scenario, render_mode="rgb_array", **_overrides(args))
    name = args.agent or env.ego_agents[0]
    if name not in env.possible_agents:
        raise UsageError(f"unknown agent {name!r}; agents: {', '.join(env.possible_agents)}")
    agent = env.possible_agents.index(name)
    frames = []
    bar = _progress(env.cfg.max_frames + 1, "frames", args)

    def grab(e: Any) -> None:
        if e.world.agent_rows[agent] >= 0:
            frames.append(render_frame(e.record, e.static_map(), agent, view_m=args.view_m, title=e.cfg.name))
        bar.update()

    try:
        rollout(env, "planner", episodes=1, seed=args.seed, on_frame=grab)
    finally:
        env.close()
        bar.close()
    if args.out.endswith(".png"):
        from PIL import Image

        Image.fromarray(frames[min(args.frame, len(frames) - 1)]).save(args.out)
    else:
        save_animation(frames[:: args.stride], args.out, fps=5.0 / args.stride)
    print(f"wrote {args.out} ({len(frames)} frames)")
    return 0


def cmd_scenarios(args: argparse.Namespace) -> int:
    """List the built-in scenarios."""
    from refpts_env.scenario import load_scenario

    for name in BUILTIN_SCENARIOS:
        cfg = load_scenario(name)
        agents = ", ".join(f"{a.name}({a.role},{a.detector})" for a in cfg.agents)
        backends = [k for k in BACKENDS if getattr(cfg.backend, k) is not None]
        print(f"{name:14s} {cfg.duration_s:5.0f}s  backends={'/'.join(backends)}  agents: {agents}")
        print(f"{'':14s} {cfg.description}")
    return 0


def cmd_benchmark(args: argparse.Namespace) -> int:
    """Any set of policies on identical seeded traffic; every metric side by side."""
    from refpts_env.benchmarking import benchmark, markdown_table, resolve_policy, summarize

    specs = split_values(args.policies)
    policies = {s.rpartition(":")[2] if ":" in s else s: resolve_policy(s) for s in specs}
    ov = _overrides(args)
    result = benchmark(
        args.scenario, policies, args.episodes, args.seed, others=args.others, evaluate_planning=True, **ov
    )
    summary = summarize(result)
    present = list(dict.fromkeys(s["metric"] for s in summary))
    wanted = split_values(args.metrics) if args.metrics != "all" else present
    metrics = [m for w in wanted for m in ([w] if w in present else [p for p in present if p.startswith(w + "_")])]
    table = markdown_table(summary, metrics)
    print(table)
    if args.out:
        from pathlib import Path

        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        _write_csv(result.rows, str(out / "rows.csv"))
        _write_csv(summary, str(out / "summary.csv"))
        (out / "table.md").write_text(table + "\n")
        print(f"rows, summary and table in {out}")
    return 0


def sweep_spec(args: argparse.Namespace) -> Any:
    """The :class:`~refpts_env.sweep.SweepSpec` the ``sweep`` arguments describe (axes in the order given)."""
    from refpts_env.sweep import Axis, SweepSpec

    axes: list[Axis] = []
    if args.fusions:
        axes.append(Axis("fusion", tuple(split_values(args.fusions))))
    for item in args.axis or []:
        key, values = _key_value(item, "--axis")
        axes.append(Axis(key, tuple(parse_value(v) for v in split_values(values))))
    if args.capacity:
        axes.append(Axis("comm.channel.capacity_bps", tuple(parse_value(v) for v in split_values(args.capacity))))
    if args.loss:
        losses = []
        for v in split_values(args.loss):
            p = parse_value(v)
            losses.append({"model": "none"} if p == 0 else {"model": "bernoulli", "p_loss": p})
        axes.append(Axis("comm.channel.loss", tuple(losses)))
    fixed = _overrides(args)
    scenarios = tuple(split_values(args.scenario))
    return SweepSpec(
        scenarios,
        tuple(axes),
        fixed,
        episodes=args.episodes,
        seed=args.seed,
        policy=args.policy,
        sender_policy=args.sender_policy,
    )


def cmd_sweep(args: argparse.Namespace) -> int:
    """Run a sweep; print mean metrics per grid point."""
    from refpts_env.sweep import run_sweep, summarize

    spec = sweep_spec(args)
    spec.validate()  # before anything runs (run_sweep validates again; cheap)
    jobs = spec.jobs()
    bar = None

    def on_job(done: int, total: int) -> None:
        nonlocal bar
        if bar is None:
            bar = _progress(total, "jobs", args)
            bar.done = done - 1
        bar.update()

    try:
        rows = run_sweep(spec, out=args.out, workers=args.workers, executor=args.executor, on_job=on_job)
    except KeyboardInterrupt:
        if bar is not None:
            bar.close()
        kept = f"; finished jobs are in {args.out}: run the same command to finish" if args.out else ""
        print(f"refpts-env: interrupted{kept}", file=sys.stderr)
        return 130
    if bar is not None:
        bar.close()
    keys = ["scenario", *(a.key for a in spec.axes)]
    print(format_table(summarize(rows, keys), (*keys, *_SWEEP_COLUMNS)))
    print(f"{len(jobs)} jobs" + (f", rows in {args.out}" if args.out else ""))
    return 0


# Options whose value may look like a negative number ("--capacity -3e5"): argparse would read it as an option.
_VALUE_OPTIONS = ("--capacity", "--loss", "--axis", "--set", "--seed", "--seconds", "--episodes", "--workers")
_NUMBERISH = re.compile(r"^-(\d|\.\d)")


def _join_negative_values(argv: Sequence[str]) -> list[str]:
    out: list[str] = []
    it = iter(range(len(argv)))
    for k in it:
        tok = argv[k]
        if tok in _VALUE_OPTIONS and k + 1 < len(argv) and _NUMBERISH.match(argv[k + 1]):
            out.append(f"{tok}={argv[k + 1]}")
            next(it, None)
        else:
            out.append(tok)
    return out


def build_parser() -> argparse.ArgumentParser:
    """The ``refpts-env`` argument parser."""
    fmt = argparse.RawDescriptionHelpFormatter
    p = _Parser(prog="refpts-env", description=__doc__.split("\n")[0], formatter_class=fmt)
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = p.add_subparsers(dest="cmd", required=True, parser_class=_Parser)

    def common(sp: argparse.ArgumentParser, scenario: str = "occluded_stop") -> None:
        sp.add_argument(
            "--scenario",
            default=scenario,
            help=f"built-in ({', '.join(BUILTIN_SCENARIOS)}) or .toml (default: %(default)s)",
        )
        sp.add_argument("--backend", choices=tuple(BACKENDS), help="default: the scenario's")
        sp.add_argument("--fusion", choices=METHODS, help="default: the scenario's")
        sp.add_argument("--seconds", type=float, help="episode duration (default: the scenario's)")
        sp.add_argument("--seed", type=int, default=0, help="seed of the first episode (default: %(default)s)")
        sp.add_argument(
            "--set",
            action="append",
            metavar="KEY=VALUE",
            help="any scenario field by its dotted path, repeatable, e.g. --set comm.channel.capacity_bps=1e6",
        )
        sp.add_argument("--quiet", action="store_true", help="no progress bar")

    def add(name: str, help_: str, fn: Any) -> argparse.ArgumentParser:
        sp = sub.add_parser(name, help=help_, description=help_, epilog=_EPILOGS.get(name), formatter_class=fmt)
        sp.set_defaults(fn=fn)
        return sp

    sp = add("demo", "one short episode on the rule planner, a row per agent", cmd_demo)
    common(sp)
    sp = add("run", "episodes with a policy, a row per episode and ego", cmd_run)
    common(sp)
    sp.add_argument("--episodes", type=int, default=3, help="default: %(default)s")
    sp.add_argument("--policy", default="planner", choices=("planner", "oracle"), help="default: %(default)s")
    sp.add_argument("--columns", help="comma-separated columns to print")
    sp.add_argument("--out", help="write all rows to this CSV")
    sp = add("render", "write an episode's bird's-eye view to GIF/MP4/PNG", cmd_render)
    common(sp)
    sp.add_argument("--out", default="episode.gif", help="default: %(default)s")
    sp.add_argument("--agent", help="agent to follow (default: the first ego)")
    sp.add_argument("--stride", type=int, default=1, help="keep every n-th frame (default: %(default)s)")
    sp.add_argument("--frame", type=int, default=0, help="frame index for a .png output (default: %(default)s)")
    sp.add_argument("--view-m", type=float, default=190.0, help="width of the view in metres (default: %(default)s)")
    add("scenarios", "list the built-in scenarios", cmd_scenarios)
    sp = add("benchmark", "planner benchmark: several policies on identical seeded traffic", cmd_benchmark)
    common(sp)
    sp.add_argument(
        "--policies",
        default="planner,oracle,refpts_env.benchmarking:keep_speed",
        help="comma-separated, the first is the reference (default: %(default)s)",
    )
    sp.add_argument("--others", default="planner", help="policy of the senders (default: %(default)s)")
    sp.add_argument("--episodes", type=int, default=10, help="seeds per policy (default: %(default)s)")
    sp.add_argument(
        "--metrics",
        default="return,collisions,min_ttc_s,hard_brakes,progress_m,plan_l2_oracle_3s_m,track_amota",
        help="rows of the table; a prefix matches the columns it begins; 'all' (default: %(default)s)",
    )
    sp.add_argument("--out", help="folder for rows.csv, summary.csv and table.md")
    sp = add("sweep", "a grid of any scenario fields x seeds, resumable, local or on Ray", cmd_sweep)
    common(sp)
    sp.set_defaults(fusion=None)
    sp.add_argument("--axis", action="append", metavar="KEY=V1,V2,...", help="a swept field and its values, repeatable")
    sp.add_argument("--fusions", help="shorthand for --axis fusion=..., e.g. none,refpts,refpts_v")
    sp.add_argument("--capacity", help="shorthand: --axis comm.channel.capacity_bps=..., bit/s")
    sp.add_argument("--loss", help="shorthand: i.i.d. packet loss probabilities (0 = no loss model)")
    sp.add_argument("--episodes", type=int, default=2, help="seeds per grid point (default: %(default)s)")
    sp.add_argument(
        "--policy", default="planner", choices=("planner", "oracle"), help="drives the egos (default: %(default)s)"
    )
    sp.add_argument("--sender-policy", choices=("planner", "oracle"), help="drives the senders (default: the --policy)")
    sp.add_argument("--workers", type=int, default=1, help="worker processes / Ray CPUs (default: %(default)s)")
    sp.add_argument("--executor", default="local", choices=("local", "ray"), help="default: %(default)s")
    sp.add_argument("--out", help="CSV of rows, appended as jobs finish and resumed when it exists")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``refpts-env`` command."""
    parser = build_parser()
    try:
        args = parser.parse_args(_join_negative_values(sys.argv[1:] if argv is None else list(argv)))
        return int(args.fn(args))
    except (UsageError, ConfigError) as e:
        print(f"refpts-env: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
