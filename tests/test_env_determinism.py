"""Same seed, same episode, bit for bit; a different seed, a different episode.

PettingZoo's ``parallel_seed_test`` stops after one step, so this is our own multi-step test:
two envs with the same seed are driven with the same random actions, with noisy detectors,
noisy localization and bursty packet loss on, and every observation, reward, termination,
truncation and info (recursively, NaN == NaN) must agree exactly. SUMO runs over traci so
both simulations live in one process and advance interleaved (shared state would show).
"""

from __future__ import annotations

import importlib.util
import os
import pickle
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import assert_identical
from numpy._core._multiarray_umath import __cpu_features__

from refpts_env.control import DISCRETE_ACTIONS
from refpts_env.env import RefPtsParallelEnv

LOSSY: dict[str, Any] = {"loss": {"model": "gilbert_elliott"}}
TRACI: dict[str, Any] = {"backend.sumo.connection": "traci"}
# Random meta-actions, mostly "keep" so that agents live long enough to exercise the whole pipeline.
_P = np.array([0.8, 0.05, 0.05, 0.05, 0.05])


def _actions(env: RefPtsParallelEnv, rng: np.random.Generator) -> dict[str, int]:
    """One action per possible agent (PettingZoo lets finished agents' actions be ignored)."""
    return {a: int(rng.choice(len(DISCRETE_ACTIONS), p=_P)) for a in env.possible_agents}


def _run_pair(make_env, scenario: str, frames: int, seeds: tuple[int, int], **overrides: Any) -> dict[str, Any]:
    """Step two envs side by side for ``frames`` frames; return everything they returned, and run statistics.

    When an episode ends (everyone crashed or was truncated) both envs are reset without a
    seed, so later episodes come from each env's own seed source.
    """
    a = make_env(scenario, **overrides)
    b = make_env(scenario, **overrides)
    out_a, out_b = [a.reset(seed=seeds[0])], [b.reset(seed=seeds[1])]
    rng_a, rng_b = np.random.default_rng(99), np.random.default_rng(99)
    stats = {"lost": 0, "received": 0, "crashed": 0, "episodes": 1}
    for _ in range(frames):
        if not (a.agents and b.agents):
            out_a.append(("metrics", a.episode_metrics(), "reset", a.reset()))
            out_b.append(("metrics", b.episode_metrics(), "reset", b.reset()))
            stats["episodes"] += 1
        ra, rb = a.step(_actions(a, rng_a)), b.step(_actions(b, rng_b))
        out_a.append(ra)
        out_b.append(rb)
        for info in ra[4].values():
            stats["lost"] += info["comm"]["packets_lost"]
            stats["received"] += info["comm"]["packets_received"]
            stats["crashed"] += info["collision"]
    out_a.append(a.episode_metrics())
    out_b.append(b.episode_metrics())
    return {"a": out_a, "b": out_b, **stats}


def test_sumo_same_seed_is_bit_identical_for_200_frames(make_env) -> None:
    # 200 frames of 40 s episodes; a shorter warm-up keeps the (traci) resets cheap.
    run = _run_pair(
        make_env, "highway", 200, (7, 7), duration_s=40.0, **{"backend.sumo.warmup_s": 10.0}, **TRACI, **LOSSY
    )
    assert len(run["a"]) == 1 + 200 + (run["episodes"] - 1) + 1
    assert_identical(run["a"], run["b"])
    # The run exercised what it claims to: V2V traffic, lost packets, agent crashes.
    assert run["received"] > 1000 and run["lost"] > 0 and run["crashed"] > 0


def test_highway_env_same_seed_is_bit_identical(make_env) -> None:
    run = _run_pair(make_env, "highway", 40, (7, 7), backend="highway_env", duration_s=6.0, **LOSSY)
    assert run["episodes"] >= 2  # the comparison spans a seedless reset
    assert_identical(run["a"], run["b"])
    assert run["received"] > 20


def test_libsumo_same_seed_is_bit_identical_across_sequential_envs(make_env) -> None:
    """libsumo: one simulation at a time; the second env replays the first exactly."""
    first = _record(make_env, "merge", 11, 60, **LOSSY)
    second = _record(make_env, "merge", 11, 60, **LOSSY)
    assert len(first) > 30
    assert_identical(first, second)


def test_reset_with_the_same_seed_replays_within_one_env(make_env) -> None:
    env = make_env("intersection", duration_s=3.0, control__action="discrete", **LOSSY)
    runs = []
    for _ in range(2):
        rng = np.random.default_rng(1)
        out = [env.reset(seed=3)]
        while env.agents:
            out.append(env.step(_actions(env, rng)))
        runs.append(out)
    assert_identical(runs[0], runs[1])


def test_seedless_resets_follow_the_last_explicit_seed(make_env) -> None:
    a = make_env("intersection", backend="highway_env", duration_s=1.0)
    b = make_env("intersection", backend="highway_env", duration_s=1.0)
    a.reset(seed=21)
    b.reset(seed=21)
    seeds = []
    for _ in range(2):
        oa, ia = a.reset()
        ob, ib = b.reset()
        assert_identical((oa, ia), (ob, ib))
        assert a.seed_used == b.seed_used != 21
        seeds.append(a.seed_used)
    assert seeds[0] != seeds[1]


def _record(make_env, scenario: str, seed: int, frames: int, **overrides: Any) -> list[Any]:
    """One env (closed afterwards, so libsumo envs can run one after another)."""
    env = make_env(scenario, duration_s=frames * 0.2, **overrides)
    rng = np.random.default_rng(99)
    out = [env.reset(seed=seed)]
    while env.agents:
        out.append(env.step(_actions(env, rng)))
    env.close()
    return out


@pytest.mark.parametrize("backend", ["sumo", "highway_env"])
def test_a_different_seed_gives_a_different_episode(make_env, backend: str) -> None:
    a = _record(make_env, "highway", 7, 10, backend=backend, **LOSSY)
    b = _record(make_env, "highway", 8, 10, backend=backend, **LOSSY)
    with pytest.raises(AssertionError):
        assert_identical(a, b)
    # Not just somewhere deep in the infos: the observations themselves differ.
    obs_a, obs_b = a[-1][0], b[-1][0]
    assert any(obs_a[k]["objects"].tobytes() != obs_b[k]["objects"].tobytes() for k in obs_a.keys() & obs_b.keys())


def test_assert_identical_is_strict() -> None:
    """The comparison helper itself: it must catch the differences determinism cares about."""
    base = {"x": np.zeros(3, np.float32), "y": [1.0, float("nan")], "z": {"k": 1}}
    assert_identical(base, {"x": np.zeros(3, np.float32), "y": [1.0, float("nan")], "z": {"k": 1}})
    for other in (
        {"x": np.zeros(3, np.float64), "y": [1.0, float("nan")], "z": {"k": 1}},  # dtype
        {"x": np.array([0, 0, 1e-30], np.float32), "y": [1.0, float("nan")], "z": {"k": 1}},  # one tiny value
        {"x": np.zeros(3, np.float32), "y": [1.0 + 1e-15, float("nan")], "z": {"k": 1}},  # last bits
        {"x": np.zeros(3, np.float32), "y": [1.0, 0.0], "z": {"k": 1}},  # NaN vs number
        {"x": np.zeros(3, np.float32), "y": [1.0, float("nan")], "z": {"k": 2}},  # nested value
        {"x": np.zeros(3, np.float32), "y": [1.0, float("nan")], "z": {"j": 1}},  # nested key
        {"x": -np.zeros(3, np.float32), "y": [1.0, float("nan")], "z": {"k": 1}},  # -0.0 vs 0.0
    ):
        with pytest.raises(AssertionError):
            assert_identical(base, other)


# One lossy intersection episode with the radio (3GPP paths, CAM background, contention), noisy
# detectors and localization, in a fresh process; everything it returned is pickled to argv[1].
_CHILD = """
import os, pickle, sys
if os.environ.get("REFPTS_TEST_NO_NUMBA"):
    sys.modules["numba"] = None  # import numba raises ImportError: every kernel falls back to numpy
import numpy as np
from numpy._core._multiarray_umath import __cpu_features__
from refpts_env.env import parallel_env
radio = {"penetration": 1.0, "background": {"model": "cam"}, "propagation": {"model": "3gpp"},
         "contention": {"model": "sepulcre"}}
scheme = os.environ.get("REFPTS_TEST_SCHEME", "refpts_vs")
env = parallel_env(
    "intersection", fusion=scheme, duration_s=6.0 if scheme == "refpts_vs" else 3.0, channel=radio,
    loss={"model": "gilbert_elliott"}, control__action="discrete",
)
rng = np.random.default_rng(99)
out = [env.reset(seed=5)]
while env.agents:
    out.append(env.step({a: int(rng.choice(5, p=[0.8, 0.05, 0.05, 0.05, 0.05])) for a in env.possible_agents}))
out.append(env.episode_metrics())
env.close()
from refpts_env.comm import layouts
from refpts_env import kernels as K
loaders = (layouts._kernels, K.radio_kernels, K.trust_kernels, K.kalman_kernels, K.geometry_kernels,
           K.candidate_kernels, K.neighbor_kernels, K.association_kernels, K.perception_kernels, K.prepare_kernels)
compiled = [f() is not None for f in loaders]
used = sorted(m for m in sys.modules if m.startswith("refpts_env.") and m.endswith("_kernels"))  # imported on use
with open(sys.argv[1], "wb") as f:
    pickle.dump(
        {"x86_v3": bool(__cpu_features__.get("X86_V3", False)), "compiled": compiled, "used": used, "run": out}, f
    )
"""


def _child_run(path: Path, **env_vars: str) -> dict[str, Any]:
    drop = ("NPY_DISABLE_CPU_FEATURES", "OPENBLAS_CORETYPE", "REFPTS_TEST_NO_NUMBA", "REFPTS_TEST_SCHEME")
    env = {k: v for k, v in os.environ.items() if k not in drop}
    subprocess.run([sys.executable, "-c", _CHILD, str(path)], check=True, env={**env, **env_vars}, timeout=600)
    with path.open("rb") as f:
        return pickle.load(f)


@pytest.mark.skipif(not __cpu_features__.get("X86_V3", False), reason="needs an x86-64-v3 (AVX2) CPU to step down from")
def test_same_run_with_numpy_simd_dispatch_and_blas_kernels_stepped_down(tmp_path: Path) -> None:
    """Same seed, same run across CPU generations (as far as this machine can show): numpy's SIMD
    dispatch lowered from x86-64-v3 (AVX2, FMA) to its v2 baseline and OpenBLAS forced to its Nehalem
    kernels give the same episode, bit for bit. (AVX-512, x86-64-v4, is not checked here.)"""
    # Capped at x86-64-v3 on an AVX-512 machine too (whose own loops are outside this check).
    v4 = "X86_V4 AVX512_ICL AVX512_SPR"
    native = _child_run(tmp_path / "native.pkl", NPY_DISABLE_CPU_FEATURES=v4)
    low = _child_run(tmp_path / "low.pkl", NPY_DISABLE_CPU_FEATURES=f"X86_V3 {v4}", OPENBLAS_CORETYPE="Nehalem")
    assert native["x86_v3"] and not low["x86_v3"]  # the child really ran on the lower dispatch level
    assert len(native["run"]) > 25
    assert_identical(native["run"], low["run"])


@pytest.mark.skipif(importlib.util.find_spec("numba") is None, reason="numba not installed: only the numpy path runs")
@pytest.mark.parametrize("scheme", ["refpts_vs", "bev_features"])
def test_same_run_with_and_without_the_compiled_kernels(tmp_path: Path, scheme: str) -> None:
    """The numba kernels (codec records, radio geometry and contention, the channel scheduler's walk and
    payload arrival, the batched detection, the fusion's screening, checks and alignment, trust screen,
    radius queries, association and candidates, the tracker, angle wrapping and frame transforms) change
    no bit of an episode that uses them: the lossy intersection episode with the radio, with reference
    points and with 40,000 KB feature maps at 6 Mbit/s, run once with numba and once with numba hidden
    (every kernel's numpy reference), is identical."""
    compiled = _child_run(tmp_path / "compiled.pkl", REFPTS_TEST_SCHEME=scheme)
    plain = _child_run(tmp_path / "plain.pkl", REFPTS_TEST_NO_NUMBA="1", REFPTS_TEST_SCHEME=scheme)
    assert compiled["compiled"][1:] == [True] * 9 and not any(plain["compiled"])
    fusion = {f"refpts_env.fusion._{k}_kernels" for k in ("prepare", "trust", "candidate", "neighbor", "association")}
    assert {"refpts_env._geometry_kernels", "refpts_env.perception._kernels", *fusion} <= set(compiled["used"])
    assert not plain["used"]
    assert ("refpts_env.comm._scheduler_kernels" in compiled["used"]) == (scheme == "bev_features")
    assert len(compiled["run"]) > 14
    assert_identical(compiled["run"], plain["run"])
