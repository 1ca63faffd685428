"""The CLI and the channel sweep runner, end to end on real SUMO."""

from __future__ import annotations

import math

import pytest
from conftest import assert_identical

from refpts_env.cli import format_table, main, parse_value, split_values
from refpts_env.config import ConfigError
from refpts_env.sweep import TIMING_COLUMNS, Axis, RowStore, SweepSpec, run_sweep, summarize


def test_demo_prints_a_per_agent_summary(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo", "--scenario", "occluded_stop", "--seconds", "2", "--fusion", "refpts"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("scenario occluded_stop on sumo, fusion refpts, seed 0: 10 frames")
    header = out[1].split()
    assert header[:4] == ["agent", "role", "frames", "return"] and "track_amota" in header
    rows = [line.split() for line in out[2:]]
    assert [r[:3] for r in rows] == [["ego", "ego", "10"], ["sender", "sender", "10"]]  # one row per agent
    assert rows[1][header.index("track_amota")] == "-"  # senders are not evaluated


def test_scenarios_lists_every_builtin(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["scenarios"]) == 0
    out = capsys.readouterr().out
    for name in ("highway", "merge", "intersection", "occluded_stop"):
        assert f"\n{name} " in "\n" + out
    assert "backends=sumo/highway_env" in out


def test_run_writes_csv(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "rows.csv"
    main(["run", "--scenario", "intersection", "--seconds", "2", "--episodes", "2", "--out", str(path)])
    lines = path.read_text().splitlines()
    assert len(lines) == 3 and lines[0].startswith("scenario,backend,fusion,policy,episode,seed,agent")
    assert [ln.split(",")[5] for ln in lines[1:]] == ["0", "1"]


def test_bad_override_is_a_clear_one_line_error(capfd) -> None:
    assert main(["demo", "--seconds", "1", "--set", "comm.channel.bogus=1"]) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown key scenario.comm.channel.bogus" in err[0]


_TINY = {"duration_s": 1.2}  # 6 frames: a job takes ~0.2 s


def _spec(**kw):
    base = dict(
        scenarios=("occluded_stop",),
        axes=(Axis("fusion", ("none", "refpts")), Axis("comm.channel.loss.p_loss", (0.0, 0.5))),
        fixed={**_TINY, "comm.channel.loss.model": "bernoulli"},
        episodes=2,
    )
    return SweepSpec(**{**base, **kw})


def _untimed(rows):
    return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]


def test_sweep_is_independent_of_parallelism_and_loss_lowers_delivery(tmp_path) -> None:
    spec = _spec(episodes=1, axes=(Axis("fusion", ("refpts",)), Axis("comm.channel.loss.p_loss", (0.0, 0.5))))
    serial = run_sweep(spec, workers=1)
    parallel = run_sweep(spec, workers=2)
    assert_identical(_untimed(serial), _untimed(parallel))
    assert [r["job"] for r in serial] == [0, 1] and len({r["job_id"] for r in serial}) == 2
    by_loss = {r["comm.channel.loss.p_loss"]: r for r in summarize(serial, ["comm.channel.loss.p_loss"])}
    assert by_loss[0.0]["comm_delivery_ratio"] == 1.0
    assert 0.2 < by_loss[0.5]["comm_delivery_ratio"] < 0.8
    assert by_loss[0.5]["comm_bytes_per_frame_rx"] < by_loss[0.0]["comm_bytes_per_frame_rx"]


def test_an_interrupted_sweep_resumes_to_the_same_rows(tmp_path, monkeypatch) -> None:
    """Stop after 3 of 8 jobs (as Ctrl-C would) and run again: only the rest runs; the file is the uninterrupted one."""
    import refpts_env.sweep as sweep

    spec = _spec()
    full = tmp_path / "full.csv"
    run_sweep(spec, out=full)
    calls = []
    real = sweep.run_job
    stop_at = [4]  # the 4th job is interrupted (Ctrl-C), once

    def flaky(job):
        calls.append(job.index)
        if len(calls) == stop_at[0]:
            stop_at[0] = -1
            raise KeyboardInterrupt
        return real(job)

    monkeypatch.setattr(sweep, "run_job", flaky)
    part = tmp_path / "part.csv"
    interrupted = False
    try:  # (pytest.raises does not catch KeyboardInterrupt)
        run_sweep(spec, out=part)
    except KeyboardInterrupt:
        interrupted = True
    assert interrupted
    kept = RowStore(part).done_ids()
    assert len(kept) == 3  # the finished jobs were written as they finished
    calls.clear()
    run_sweep(spec, out=part)
    assert calls == [3, 4, 5, 6, 7]  # only the jobs that had not finished
    a, b = RowStore(full).records(), RowStore(part).records()
    assert_identical(_untimed(a), _untimed(b))
    calls.clear()
    run_sweep(spec, out=part)
    assert calls == []  # nothing left to do


def test_a_cut_off_last_line_is_dropped_and_its_job_runs_again(tmp_path) -> None:
    spec = _spec(episodes=1, axes=(Axis("fusion", ("none", "refpts")),))
    out = tmp_path / "rows.csv"
    run_sweep(spec, out=out)
    text = out.read_text()
    out.write_text(text[: text.rstrip("\n").rfind("\n") + 1] + "deadbeef,1,occl")  # a crash mid-row
    store = RowStore(out)
    assert len(store.done_ids()) == 1
    assert len(run_sweep(spec, out=out)) == 2


def test_rows_carry_every_axis_value_and_override(tmp_path) -> None:
    spec = _spec(episodes=1, axes=(Axis("comm.channel.latency_s", (0.0, 0.1)),), fixed={**_TINY, "fusion": "refpts"})
    rows = run_sweep(spec, out=tmp_path / "r.csv")
    assert [r["comm.channel.latency_s"] for r in rows] == [0.0, 0.1]
    assert all(r["duration_s"] == 1.2 and r["fusion"] == "refpts" and r["scenario"] == "occluded_stop" for r in rows)
    assert all(isinstance(r["frames"], int) and isinstance(r["collisions"], int) for r in rows)  # counts are ints


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--loss", "0,0.3,1.5"], "p_loss must be in [0, 1], got 1.5"),
        (["--capacity", "-3e5"], "capacity_bps must be in"),
        (["--axis", "comm.channel.bogus=1,2"], "unknown key scenario.comm.channel.bogus"),
        (["--axis", "comm.channel.latency_s"], "--axis takes KEY=VALUE"),
        (["--fusions", "none,nope"], "fusion.method must be one of"),
        (["--workers", "0"], "workers must be an integer >= 1"),
        (["--executor", "spark"], "invalid choice: 'spark'"),
    ],
)
def test_a_bad_sweep_argument_fails_before_any_job_with_one_line(tmp_path, capfd, argv, message, monkeypatch) -> None:
    import refpts_env.sweep as sweep

    ran = []
    monkeypatch.setattr(sweep, "run_job", lambda job: ran.append(job) or [])
    out = tmp_path / "x.csv"
    rc = main(["sweep", "--scenario", "occluded_stop", "--seconds", "1", "--out", str(out), "--quiet", *argv])
    err = capfd.readouterr().err.strip().splitlines()
    assert rc == 2 and ran == [] and not out.exists()
    assert len(err) == 1 and err[0].startswith("refpts-env: error: ") and message in err[0], err


def test_sweep_command_prints_a_summary_and_resumes(tmp_path, capsys) -> None:
    out = tmp_path / "s.csv"
    argv = ["sweep", "--scenario", "occluded_stop", "--seconds", "1", "--fusions", "none,refpts", "--episodes", "1"]
    argv += ["--axis", 'comm.channel.loss={model = "bernoulli", p_loss = 0.2}', "--out", str(out), "--quiet"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "2 jobs, rows in" in text and "refpts" in text and "none" in text
    before = out.read_text()
    assert main(argv) == 0  # resumed: nothing to do, same file
    assert out.read_text() == before


def test_split_values_respects_brackets_and_quotes() -> None:
    assert split_values('1e4, 1e5,{a = 1, b = 2},"x,y",[1, 2]') == ["1e4", "1e5", "{a = 1, b = 2}", '"x,y"', "[1, 2]"]
    assert [parse_value(v) for v in split_values("-3e5,true,bernoulli")] == [-3e5, True, "bernoulli"]


def test_help_shows_defaults_and_examples_and_version(capsys) -> None:
    with pytest.raises(SystemExit) as e:
        main(["sweep", "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert "examples:" in text and "(default: 2)" in text and "--axis KEY=V1,V2,..." in text
    with pytest.raises(SystemExit):
        main(["--version"])
    assert capsys.readouterr().out.startswith("refpts-env 0.")


def test_format_table() -> None:
    text = format_table([{"a": 1, "b": 0.5}, {"a": 22, "b": math.nan}], ("a", "b", "missing"))
    assert text.splitlines() == [" a      b", " 1  0.500", "22    nan"]


def test_variants_are_named_bundles_of_overrides(tmp_path) -> None:
    spec = SweepSpec(
        ("occluded_stop",),
        (Axis("comm.channel.loss.p_loss", (0.0,)),),
        {**_TINY, "comm.channel.loss.model": "bernoulli"},
        variants={"ego_only": {"fusion": "none"}, "adaptive": {"fusion": "refpts_vs", "comm.policy.kind": "adaptive"}},
    )
    rows = run_sweep(spec)
    assert [(r["variant"], r["fusion"]) for r in rows] == [("ego_only", "none"), ("adaptive", "refpts_vs")]
    assert rows[1]["comm.policy.kind"] == "adaptive" and rows[0]["comm_bytes_per_frame_rx"] == 0
    with pytest.raises(ConfigError, match="variant"):
        SweepSpec(("occluded_stop",), (Axis("variant", (1,)),))


def test_benchmark_command_runs_policies_on_the_same_seeds(tmp_path, capsys) -> None:
    out = tmp_path / "bench"
    argv = ["benchmark", "--scenario", "occluded_stop", "--seconds", "1", "--episodes", "2"]
    argv += ["--policies", "planner,oracle", "--metrics", "return,collisions", "--out", str(out), "--quiet"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "planner" in text and "oracle" in text and "return" in text
    import csv

    with (out / "rows.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert sorted((r["policy"], r["seed"]) for r in rows) == [
        ("oracle", "0"),
        ("oracle", "1"),
        ("planner", "0"),
        ("planner", "1"),
    ]
