"""Regression harness: the rows of the studies and a tiny sweep, recorded and compared.

A refactor must not change what the env computes. The runs use the Python that runs this
script and the ``refpts_env`` it imports (to record a baseline of an older commit, run this
file from that commit's worktree with a venv where that commit is installed). ``record`` runs, each in a fresh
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
    ("tracking_study", ("{root}/experiments/tracking_study.py", "--episodes", "2", "--out", "{out}")),
    ("closed_loop_study", ("{root}/experiments/closed_loop_study.py", "--episodes", "2", "--out", "{out}")),
    (
        "sweep",
        (
            "-c",
            "import sys; from refpts_env.cli import main; sys.exit(main())",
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
        args = [sys.executable, *(a.format(out=out, root=ROOT) for a in argv)]
        print(f"[{name}] {' '.join(args[1:])}", flush=True)
        # Run from the output folder: the installed package is measured, not a source folder that
        # happens to be the working directory.
        subprocess.run(args, cwd=out, check=True, stdout=subprocess.DEVNULL)
        if not (out / f"{name}.csv").is_file():
            raise SystemExit(f"{name} wrote no {name}.csv in {out}")


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def compare(a: Path, b: Path, max_report: int = 20, allow_new_columns: bool = False) -> int:
    """Print the differences between two recorded folders; return the number of differences.

    A difference is a differing row count, a column in only one folder (unless ``allow_new_columns``
    and the column is new in the second), or a differing cell (timing columns aside). Cells are
    compared as the CSV writes them (``repr`` of floats: exact).
    """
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
        new = sorted(cols_b - cols_a)
        if new:
            print(f"[{name}] columns new in the second folder: {', '.join(new)}")
            if not allow_new_columns:
                diffs += [f"column {c!r} only in second" for c in new]
        diffs += [f"column {c!r} only in first" for c in sorted(cols_a - cols_b)]
        per_column: dict[str, int] = {}
        for k, (x, y) in enumerate(zip(ra, rb, strict=False)):
            for c in sorted((cols_a & cols_b) - TIMING_COLUMNS):
                if x[c] != y[c]:
                    per_column[c] = per_column.get(c, 0) + 1
                    where = f"{x.get('scenario', '')} {x.get('config', x.get('fusion', ''))} seed {x.get('seed', '')}"
                    diffs.append(f"row {k} ({where}) {c}: {x[c]} -> {y[c]}")
        total += len(diffs)
        verdict = "identical (timing columns aside)" if not diffs else f"{len(diffs)} differences"
        print(f"[{name}] {len(ra)} rows: {verdict}")
        if per_column:
            print("    differing cells per column: " + ", ".join(f"{c} {n}" for c, n in sorted(per_column.items())))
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
    c.add_argument("--allow-new-columns", action="store_true", help="columns added in the second folder are fine")
    c.add_argument("--max-report", type=int, default=20, help="differences printed per run")
    args = ap.parse_args(argv)
    if args.cmd == "record":
        record(args.out.resolve(), set(args.only.split(",")) if args.only else None)
        return 0
    return 1 if compare(args.a, args.b, args.max_report, args.allow_new_columns) else 0


if __name__ == "__main__":
    raise SystemExit(main())
