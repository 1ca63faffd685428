"""The CLI and the channel sweep runner, end to end on real SUMO."""

from __future__ import annotations

import math

import pytest
from conftest import assert_identical

from refpts_env.cli import format_table, main
from refpts_env.sweep import SweepSpec, run_sweep, summarize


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


def test_bad_override_is_a_clear_error() -> None:
    from refpts_env.config import ConfigError

    with pytest.raises(ConfigError, match=r"unknown key scenario\.comm\.channel\.bogus"):
        main(["demo", "--seconds", "1", "--set", "comm.channel.bogus=1"])


def test_sweep_is_independent_of_parallelism_and_loss_lowers_delivery() -> None:
    spec = SweepSpec(
        "occluded_stop",
        capacities_bps=(6e6,),
        loss_probs=(0.0, 0.5),
        fusions=("refpts",),
        episodes=1,
        overrides={"duration_s": 2.0},
    )
    serial = run_sweep(spec, workers=1)
    parallel = run_sweep(spec, workers=2)
    drop = ("wall_s", "frames_per_s")
    assert_identical(
        [{k: v for k, v in r.items() if k not in drop} for r in serial],
        [{k: v for k, v in r.items() if k not in drop} for r in parallel],
    )
    by_loss = {r["p_loss"]: r for r in summarize(serial)}
    assert by_loss[0.0]["comm_delivery_ratio"] == 1.0
    assert 0.3 < by_loss[0.5]["comm_delivery_ratio"] < 0.7
    assert by_loss[0.5]["comm_bytes_per_frame_rx"] < by_loss[0.0]["comm_bytes_per_frame_rx"]


def test_format_table() -> None:
    text = format_table([{"a": 1, "b": 0.5}, {"a": 22, "b": math.nan}], ("a", "b", "missing"))
    assert text.splitlines() == [" a      b", " 1  0.500", "22    nan"]
