"""The vectorized runner: env k of the vector replays a plain env seeded ``seed + k``, bit for bit.

Short SUMO episodes (3 s = 15 frames, full pipeline, bursty loss) so that the comparison spans
Gymnasium's next-step autoreset (the step after an episode ends resets that env without a seed, from
its own seed source). Worker errors must name the env index; ``close`` must stop every worker.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from refpts_env.single_agent import RefPtsSingleAgentEnv
from refpts_env.vector_env import RefPtsVectorEnv, VectorEnvError, make_vector_env

KW: dict[str, Any] = {
    "observation": "flat",
    "duration_s": 3.0,
    "loss": {"model": "gilbert_elliott"},
    "backend.sumo.warmup_s": 5.0,
}
SEED = 11
STEPS = 20  # > 15 frames: one autoreset inside


def _actions(n_envs: int) -> np.ndarray:
    rng = np.random.default_rng(3)
    return rng.choice(5, size=(STEPS, n_envs), p=[0.7, 0.1, 0.1, 0.05, 0.05])


def _plain_run(k: int, actions: np.ndarray) -> list[tuple[np.ndarray, float, bool, bool]]:
    """Env ``k``'s trajectory replayed on a plain env with Gymnasium's next-step autoreset."""
    env = RefPtsSingleAgentEnv("highway", **KW)
    try:
        obs, _ = env.reset(seed=SEED + k)
        out = [(obs, 0.0, False, False)]
        done = False
        for a in actions[:, k]:
            if done:
                obs, _ = env.reset()
                out.append((obs, 0.0, False, False))
                done = False
                continue
            obs, r, te, tr, _ = env.step(int(a))
            out.append((obs, r, te, tr))
            done = te or tr
        return out
    finally:
        env.close()


def test_env_k_of_the_vector_equals_a_plain_env_seeded_seed_plus_k() -> None:
    actions = _actions(2)
    with make_vector_env("highway", 2, **KW) as venv:
        assert isinstance(venv, RefPtsVectorEnv) and venv.num_envs == 2
        obs, _ = venv.reset(seed=SEED)
        vec = [[(obs[k].copy(), 0.0, False, False)] for k in range(2)]
        for a in actions:
            obs, rew, term, trunc, _ = venv.step(a)
            for k in range(2):
                vec[k].append((obs[k].copy(), float(rew[k]), bool(term[k]), bool(trunc[k])))
    ended = 0
    for k in range(2):
        plain = _plain_run(k, actions)
        assert len(plain) == len(vec[k]) == STEPS + 1
        for t, ((o1, r1, te1, tr1), (o2, r2, te2, tr2)) in enumerate(zip(vec[k], plain, strict=True)):
            assert o1.dtype == o2.dtype and o1.tobytes() == o2.tobytes(), f"env {k}, step {t}: observations differ"
            assert (r1, te1, tr1) == (r2, te2, tr2), f"env {k}, step {t}"
        ended += sum(te or tr for _, _, te, tr in plain)
    assert ended >= 2  # every env finished an episode and was autoreset inside the run
    # Different seeds, different episodes.
    assert vec[0][1][0].tobytes() != vec[1][1][0].tobytes()


def test_worker_error_names_the_env_and_close_stops_every_worker() -> None:
    venv = make_vector_env("highway", 2, **KW)
    try:
        venv.reset(seed=0)
        with pytest.raises(VectorEnvError, match=r"^env 1: ValueError: action for 'ego'") as err:
            venv.step(np.array([0, 99]))
        assert err.value.index == 1 and err.value.exc_type == "ValueError"
        assert "Traceback" in err.value.worker_traceback
    finally:
        venv.close()
        venv.close()  # idempotent
    assert venv.closed
    assert not any(p.is_alive() for p in venv.processes)


@pytest.mark.parametrize("bad", [0, -1, 1.5, True])
def test_make_vector_env_rejects_a_bad_env_count(bad: Any) -> None:
    with pytest.raises(ValueError, match="num_envs"):
        make_vector_env("highway", bad)
