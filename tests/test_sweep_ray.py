"""The Ray executor gives the local executor's rows (a tiny sweep on a local Ray instance)."""

from __future__ import annotations

import pytest
from conftest import assert_identical

from refpts_env.sweep import TIMING_COLUMNS, Axis, SweepSpec, run_sweep

ray = pytest.importorskip("ray")
if not hasattr(ray, "init"):  # a Ray session folder (e.g. /tmp/ray) in the working directory, not Ray
    pytest.skip("ray is not installed (only a folder named ray is importable)", allow_module_level=True)


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def test_ray_and_local_executors_give_identical_rows(local_ray, tmp_path) -> None:
    spec = SweepSpec(
        ("occluded_stop",),
        (Axis("fusion", ("none", "refpts")), Axis("comm.channel.loss", ({"model": "bernoulli", "p_loss": 0.3},))),
        {"duration_s": 1.2},
        episodes=2,
    )
    local = run_sweep(spec, out=tmp_path / "local.csv", workers=2, executor="local")
    remote = run_sweep(spec, out=tmp_path / "ray.csv", workers=2, executor="ray")
    assert len(local) == 4 and [r["job"] for r in remote] == [0, 1, 2, 3]

    def untimed(rows):
        return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]

    assert_identical(untimed(local), untimed(remote))
    assert len({r["comm_bytes_per_frame_rx"] for r in local}) > 1  # the grid points really differ
