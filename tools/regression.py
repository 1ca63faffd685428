"""Regression harness: the rows of the studies and a tiny sweep, recorded and compared.

A refactor must not change what the env computes. ``record`` runs, each in a fresh
process, ``experiments/tracking_study.py`` (2 episodes), ``experiments/closed_loop_study.py``
(2 episodes) and a tiny ``refpts-env sweep``, and keeps their CSV rows in a folder;
``compare`` says, row by row and column by column, where two such folders differ, ignoring
the columns that measure time.

Usage::

    python tools/regression.py record out/regress-before
    # ... change the code ...
    python tools/regression.py record out/regress-after
    python tools/regression.py compare out/regress-before out/regress-after
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: Columns that measure wall time, not what the env computed.
TIMING_COLUMNS = frozenset({"wall_s", "frames_per_s", "wall_time_s", "frames_per_wall_s"})

#: (name, argv); each writes ``<name>.csv`` into the output folder ``{out}``.
RUNS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("tracking_study", ("experiments/tracking_study.py", "--episodes", "2", "--out", "{out}")),
    ("closed_loop_study", ("experiments/closed_loop_study.py", "--episodes", "2", "--out", "{out}")),
    (
        "sweep",
        (
            "-m",
            "refpts_env.cli",
            "sweep",
            "--scenario",
            "occluded_stop",
            "--capacity",
            "3e5,6e6",
            "--loss",
            "0,0.3",
            "--fusions",
            "none,refpts",
            "--episodes",
            "1",
            "--seconds",
            "10",
            "--out",
            "{out}/sweep.csv",
        ),
    ),
)


def record(out: Path, only: set[str] | None = None) -> None:
    """Run every study into ``out`` (CSV files named after the runs)."""
    out.mkdir(parents=True, exist_ok=True)
    for name, argv in RUNS:
        if only and name not in only:
            continue
        args = [sys.executable, *(a.format(out=out) for a in argv)]
        print(f"[{name}] {' '.join(args[1:])}", flush=True)
        subprocess.run(args, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
        if not (out / f"{name}.csv").is_file():
            raise SystemExit(f"{name} wrote no {name}.csv in {out}")


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def compare(a: Path, b: Path, max_report: int = 20) -> int:
    """Print the differences between two recorded folders; return the number of differing cells."""
    total = 0
    for name, _ in RUNS:
        pa, pb = a / f"{name}.csv", b / f"{name}.csv"
        if not (pa.is_file() and pb.is_file()):
            print(f"[{name}] missing in {'first' if not pa.is_file() else 'second'} folder")
            total += 1
            continue
        ra, rb = _rows(pa), _rows(pb)
        diffs: list[str] = []
        if len(ra) != len(rb):
            diffs.append(f"{len(ra)} rows vs {len(rb)} rows")
        cols_a = set(ra[0]) if ra else set()
        cols_b = set(rb[0]) if rb else set()
        for c in sorted(cols_a ^ cols_b):
            diffs.append(f"column {c!r} only in {'first' if c in cols_a else 'second'}")
        for k, (x, y) in enumerate(zip(ra, rb, strict=False)):
            for c in sorted((cols_a & cols_b) - TIMING_COLUMNS):
                if x[c] != y[c]:
                    diffs.append(
                        f"row {k} ({x.get('scenario', '')} {x.get('fusion', '')} seed {x.get('seed', '')}) {c}: {x[c]} -> {y[c]}"
                    )
        total += len(diffs)
        print(
            f"[{name}] {len(ra)} rows: "
            + ("identical (timing columns aside)" if not diffs else f"{len(diffs)} differences")
        )
        for d in diffs[:max_report]:
            print("   ", d)
        if len(diffs) > max_report:
            print(f"    ... {len(diffs) - max_report} more")
    return total


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record", help="run the studies into a folder")
    r.add_argument("out", type=Path)
    r.add_argument("--only", help="comma-separated run names: " + ",".join(n for n, _ in RUNS))
    c = sub.add_parser("compare", help="compare two recorded folders")
    c.add_argument("a", type=Path)
    c.add_argument("b", type=Path)
    args = ap.parse_args(argv)
    if args.cmd == "record":
        record(args.out.resolve(), set(args.only.split(",")) if args.only else None)
        return 0
    return 1 if compare(args.a, args.b) else 0


if __name__ == "__main__":
    raise SystemExit(main())
