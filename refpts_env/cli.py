"""Command line: ``refpts-env demo | run | render | sweep | scenarios``."""

from __future__ import annotations

import argparse
import csv
import math
import sys
from collections.abc import Sequence
from typing import Any

from refpts_env.backends import BACKENDS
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
    "plan_l2_oracle_avg_3s",
)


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


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    ov: dict[str, Any] = {}
    if getattr(args, "backend", None):
        ov["backend"] = args.backend
    if getattr(args, "fusion", None):
        ov["fusion"] = args.fusion
    if getattr(args, "seconds", None):
        ov["duration_s"] = args.seconds
    ov["control.action"] = "continuous"
    for item in getattr(args, "set", None) or []:
        key, _, value = item.partition("=")
        ov[key] = _parse_value(value)
    return ov


def _parse_value(text: str) -> Any:
    import tomllib

    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _run(args: argparse.Namespace, per_agent: bool) -> list[dict[str, Any]]:
    from refpts_env.env import parallel_env
    from refpts_env.rollout import rollout

    env = parallel_env(args.scenario, **_overrides(args))
    try:
        policies: Any = args.policy
        rows = rollout(env, policies, episodes=args.episodes, seed=args.seed, all_agents=per_agent)
    finally:
        env.close()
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
        raise SystemExit(f"unknown agent {name!r}; agents: {', '.join(env.possible_agents)}")
    agent = env.possible_agents.index(name)
    frames = []

    def grab(e: Any) -> None:
        if e.world.agent_rows[agent] >= 0:
            frames.append(render_frame(e.record, e.static_map(), agent, view_m=args.view_m, title=e.cfg.name))

    try:
        rollout(env, "planner", episodes=1, seed=args.seed, on_frame=grab)
    finally:
        env.close()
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


def cmd_sweep(args: argparse.Namespace) -> int:
    """Sweep channel capacity and packet loss; print mean metrics per setting."""
    from refpts_env.sweep import SweepSpec, run_sweep, summarize

    spec = SweepSpec(
        scenario=args.scenario,
        capacities_bps=tuple(float(x) for x in args.capacity.split(",")),
        loss_probs=tuple(float(x) for x in args.loss.split(",")),
        fusions=tuple(args.fusions.split(",")),
        episodes=args.episodes,
        seed=args.seed,
        overrides=_overrides(args),
    )
    rows = run_sweep(spec, workers=args.workers, use_ray=args.ray)
    print(
        format_table(
            summarize(rows),
            (
                "fusion",
                "capacity_bps",
                "p_loss",
                "episodes",
                "track_amota",
                "track_recall",
                "collisions",
                "comm_bytes_per_frame_rx",
                "comm_bytes_per_frame_tx",
                "comm_delivery_ratio",
            ),
        )
    )
    if args.out:
        _write_csv(rows, args.out)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``refpts-env`` command."""
    p = argparse.ArgumentParser(prog="refpts-env", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)

    def common(sp: argparse.ArgumentParser, scenario: str = "occluded_stop") -> None:
        sp.add_argument("--scenario", default=scenario, help=f"built-in ({', '.join(BUILTIN_SCENARIOS)}) or .toml")
        sp.add_argument("--backend", choices=tuple(BACKENDS))
        sp.add_argument("--fusion", choices=METHODS)
        sp.add_argument("--seconds", type=float, help="episode duration (overrides the scenario)")
        sp.add_argument("--seed", type=int, default=0)
        sp.add_argument(
            "--set",
            action="append",
            metavar="KEY=VALUE",
            help="any scenario field, e.g. --set comm.channel.capacity_bps=1e6",
        )

    sp = sub.add_parser("demo", help="one short episode, per-agent summary")
    common(sp)
    sp.set_defaults(fn=cmd_demo)
    sp = sub.add_parser("run", help="episodes with a policy, one row per episode and ego")
    common(sp)
    sp.add_argument("--episodes", type=int, default=3)
    sp.add_argument("--policy", default="planner", choices=("planner", "oracle"))
    sp.add_argument("--columns", help="comma-separated columns to print")
    sp.add_argument("--out", help="write all rows to this CSV")
    sp.set_defaults(fn=cmd_run)
    sp = sub.add_parser("render", help="write an episode's bird's-eye view to GIF/MP4/PNG")
    common(sp)
    sp.add_argument("--out", default="episode.gif")
    sp.add_argument("--agent", help="agent to follow (default: first ego)")
    sp.add_argument("--stride", type=int, default=1, help="keep every n-th frame")
    sp.add_argument("--frame", type=int, default=0, help="frame index for a .png output")
    sp.add_argument("--view-m", type=float, default=190.0, help="width of the view in metres")
    sp.set_defaults(fn=cmd_render)
    sp = sub.add_parser("scenarios", help="list built-in scenarios")
    sp.set_defaults(fn=cmd_scenarios)
    sp = sub.add_parser("sweep", help="channel capacity x packet loss sweep")
    common(sp)
    sp.add_argument("--capacity", default="3e5,1e6,6e6", help="bit/s, comma-separated")
    sp.add_argument("--loss", default="0,0.1,0.3", help="Bernoulli packet loss, comma-separated")
    sp.add_argument("--fusions", default="none,refpts,refpts_v")
    sp.add_argument("--episodes", type=int, default=2)
    sp.add_argument("--workers", type=int, default=1, help="local worker processes")
    sp.add_argument("--ray", action="store_true", help="run on a Ray cluster (pip install '.[ray]')")
    sp.add_argument("--out", help="write all rows to this CSV")
    sp.set_defaults(fn=cmd_sweep)
    args = p.parse_args(argv)
    return int(args.fn(args))


if __name__ == "__main__":
    sys.exit(main())
