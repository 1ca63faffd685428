"""The per-record agent columns (``FrameRecord.columns``) give the infos, rewards, ego vectors and safety
speeds exactly what the per-item numpy reads they replaced gave.

The references below are copies of the code before the columns (issue 13, glue); they are compared bit
for bit (``assert_identical``: types too) on random worlds with the backends' dtypes and others (float32
velocities and odometers, integer flags and lanes), edge values (NaN, inf, overflowing speeds) and agents
that are absent, or present without a row.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest
from conftest import assert_identical
from test_perception import agent_states, make_world

from refpts_env import observation
from refpts_env.frame import AgentColumns, AgentFrame, Decision, FrameRecord
from refpts_env.infos import agent_info, fusion_counts
from refpts_env.metrics.recorders import _speed
from refpts_env.reward import Outcome, RewardConfig, outcome, reward
from refpts_env.types import WorldState

EDGES = np.array([np.nan, np.inf, -np.inf, 0.0, -0.0, 1e-300, 1e300, 2.0**-1074])


def _ref_agent_info(record: FrameRecord, i: int, last_odometer: float) -> dict[str, Any]:
    world = record.world
    ag = world.agents
    present = bool(ag.present[i])
    row = int(world.agent_rows[i])
    info: dict[str, Any] = {
        "time": float(world.time),
        "frame": record.index,
        "speed": float(np.hypot(*world.vel[row])) if present else 0.0,
        "lane": int(ag.lane_index[i]) if present else -1,
        "collision": bool(ag.collided[i]),
        "on_road": bool(ag.on_road[i]) if present else False,
        "odometer": float(ag.odometer[i]) if present else float(last_odometer),
    }
    a = record.agents[i]
    info["comm"] = dict(a.comm)
    if a.fused is not None:
        info["fusion"] = fusion_counts(a.fused.stats)
    if a.tracks is not None:
        info["n_tracks"] = len(a.tracks.objects)
    return info


def _ref_outcome(prev: FrameRecord, cur: FrameRecord, i: int) -> Outcome:
    ag = cur.world.agents
    present = bool(ag.present[i])
    done_route = bool(ag.route_done[i])
    collided = bool(ag.collided[i]) or not (present or done_route)
    offroad = present and not bool(ag.on_road[i])
    progress = float(ag.odometer[i] - float(prev.world.agents.odometer[i])) if present else 0.0
    return Outcome(present, collided, offroad, done_route, progress)


def _ref_reward(cfg: RewardConfig, frame_dt: float, prev: FrameRecord, cur: FrameRecord, i: int, out: Outcome) -> float:
    ag = cur.world.agents
    vref = max(float(ag.speed_limit[i]) if out.present else 1.0, 1.0) * frame_dt
    accel = cur.agents[i].accel
    jerk = (accel - prev.agents[i].accel) / frame_dt
    return float(
        cfg.progress * out.progress_m / vref
        + (cfg.collision if out.collided else 0.0)
        + (cfg.offroad if out.offroad else 0.0)
        - cfg.comfort * (accel / cfg.accel_scale) ** 2
        - cfg.jerk * (jerk / cfg.jerk_scale) ** 2
    )


def _ref_speed(record: FrameRecord, i: int) -> float:
    row = int(record.world.agent_rows[i])
    return float(np.hypot(*record.world.vel[row])) if row >= 0 else 0.0


def _ref_ego_speed(record: FrameRecord, i: int) -> float:
    vel = record.world.vel[int(record.world.agent_rows[i])]
    return float(np.hypot(vel[0], vel[1]))


def _random_world(rng: np.random.Generator, trial: int) -> WorldState:
    """A world of 1-5 objects, its first rows agents (some absent), with random dtypes and edge values."""
    n_obj = int(rng.integers(1, 6))
    n = int(rng.integers(1, n_obj + 1))
    world = make_world([tuple(rng.normal(0.0, 10.0, 8)) for _ in range(n_obj)], n_agents=n)
    edgy = trial % 2 == 1

    def col(dtype: Any, scale: float) -> np.ndarray:
        a = rng.normal(0.0, scale, n)
        if edgy:
            hit = rng.random(n) < 0.3
            a[hit] = rng.choice(EDGES, int(hit.sum()))
        return a.astype(dtype)

    def flags() -> np.ndarray:
        f = rng.random(n) < 0.5
        return f if trial % 3 else f.astype(rng.choice([np.int8, np.int64, np.float64]))

    present = rng.random(n) < 0.8
    rows = np.where(present, np.arange(n), -1)
    if trial % 7 == 3:  # present without a row: the reads fall on the last row, as numpy indexing does
        rows[0] = -1
    ints = rng.choice([np.int64, np.int32, np.int8])
    ag = dataclasses.replace(
        world.agents,
        present=present if trial % 4 else present.astype(np.int8),
        lane_index=rng.integers(0, 4, n).astype(ints) if trial % 5 else col(np.float64, 2.0),
        on_road=flags(),
        collided=flags(),
        route_done=flags(),
        odometer=col(rng.choice([np.float64, np.float32]), 100.0) if trial % 6 else rng.integers(0, 9, n),
        speed_limit=col(rng.choice([np.float64, np.float32]), 30.0),
    )
    vel = world.vel * rng.choice([1.0, 1e300])
    if edgy:
        vel[rng.random(vel.shape) < 0.2] = rng.choice(EDGES)
    vel = vel.astype(rng.choice([np.float64, np.float32])) if trial % 8 else vel
    return dataclasses.replace(world, agents=ag, agent_rows=rows.astype(ints), vel=vel, time=float(trial))


def _record(rng: np.random.Generator, world: WorldState, index: int) -> FrameRecord:
    n = world.agent_rows.shape[0]
    accel = [float(rng.choice([0.5, -3.0 + 2.0**-30, 2.0, np.nan])) for _ in range(n)]
    agents = tuple(AgentFrame(True, decision=Decision(0.0, accel[k], 0) if k % 2 else None) for k in range(n))
    return FrameRecord(index, world.time, world, agents)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # inf - inf odometers, in both
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_infos_rewards_and_speeds_from_the_columns_equal_the_per_item_reads(seed: int) -> None:
    """agent_info, outcome, reward, the safety speed and the ego vector's speed: bit for bit, types too."""
    rng = np.random.default_rng(seed)
    cfg = RewardConfig()
    for trial in range(150):
        prev_world = _random_world(rng, trial)
        # The next frame: the same agents (one odometer array layout), new values.
        cur_world = _random_world(rng, trial)
        n = min(prev_world.agent_rows.shape[0], cur_world.agent_rows.shape[0])
        prev, cur = _record(rng, prev_world, trial), _record(rng, cur_world, trial + 1)
        for i in range(n):
            try:
                want = _ref_outcome(prev, cur, i)
            except (ValueError, OverflowError) as e:  # the same error either way
                with pytest.raises(type(e)):
                    outcome(prev, cur, i)
                continue
            got = outcome(prev, cur, i)
            assert_identical(dataclasses.astuple(got), dataclasses.astuple(want))
            assert_identical(reward(cfg, 0.1, prev, cur, i, got), _ref_reward(cfg, 0.1, prev, cur, i, want))
            last = float(prev.world.agents.odometer[i])
            assert_identical(float(prev.columns().odometer[i]), last)
            try:
                ref_info = _ref_agent_info(cur, i, last)
            except (ValueError, OverflowError) as e:
                with pytest.raises(type(e)):
                    agent_info(cur, i, last)
                continue
            assert_identical(agent_info(cur, i, last), ref_info)
            assert_identical(_speed(cur, i), _ref_speed(cur, i))
            if int(cur.world.agent_rows[i]) >= 0:
                assert_identical(cur.columns().speed[i], _ref_ego_speed(cur, i))
                assert observation.ego_vector(cur, i)[0] == np.float32(_ref_ego_speed(cur, i)) or np.isnan(
                    _ref_ego_speed(cur, i)
                )


def test_columns_of_an_empty_world_and_once_per_record() -> None:
    """No objects: every speed 0.0 (nobody is present); the columns are computed once per record."""
    world = make_world([], n_agents=0)
    ag = dataclasses.replace(agent_states(2), present=np.zeros(2, bool))
    world = dataclasses.replace(world, agents=ag, agent_rows=np.full(2, -1))
    rec = FrameRecord(0, 0.0, world, (AgentFrame(False), AgentFrame(False)))
    col = rec.columns()
    assert col.speed == [0.0, 0.0] and col.present == [False, False] and col.rows == [-1, -1]
    assert rec.columns() is col
    assert isinstance(col, AgentColumns)
    for i in range(2):
        assert_identical(agent_info(rec, i, 3.5), _ref_agent_info(rec, i, 3.5))


def _same_instance(a: Any, b: Any) -> None:
    """The same class and instance dict (keys in the same order, values the same objects)."""
    assert type(a) is type(b)
    assert list(a.__dict__) == list(b.__dict__)
    for k, v in a.__dict__.items():
        assert v is b.__dict__[k] or (isinstance(v, dict) and v == b.__dict__[k] and not v), k


def test_new_builds_what_the_dataclass_constructor_builds() -> None:
    """``Decision.new`` / ``AgentFrame.new`` / ``FrameRecord.new``: the constructor's instance (dict and order),
    still frozen, and ``dataclasses.replace`` / pickling / the derived memo work on it as on a constructed one."""
    import pickle

    plan = np.zeros((3, 2))
    d_args = (1.5, -2.0, 1, plan, None)
    _same_instance(Decision.new(*d_args), Decision(*d_args))
    dec = Decision.new(*d_args)
    comm = {"links": {}}
    # Distinct objects in every field (a field written into another would show).
    a_args = (True, object(), object(), ("sent",), ("received",), object(), object(), comm, dec)
    _same_instance(AgentFrame.new(*a_args), AgentFrame(*a_args))
    world = make_world([(0.0, 0.0, 0.0, 4.5, 1.8, 1.5, 1.0, 0.0)], n_agents=1)
    frames = (AgentFrame.new(True, None, None, (), (), None, None, comm, dec),)
    r_args = (3, 0.3, world, frames, "full", object(), 120.0, 7)
    rec, ref = FrameRecord.new(*r_args), FrameRecord(*r_args)
    _same_instance(rec, ref)
    assert rec._derived is not FrameRecord.new(*r_args)._derived  # a fresh memo per record
    with pytest.raises(dataclasses.FrozenInstanceError):
        rec.index = 4  # type: ignore[misc]
    assert dataclasses.replace(rec, index=4).index == 4
    assert rec.columns() is rec.columns()
    back = pickle.loads(pickle.dumps(FrameRecord.new(3, 0.3, world, frames, "full", None, 120.0, 7)))
    assert back.index == 3 and back.agents[0].decision.accel == -2.0 and back.episode_seed == 7
