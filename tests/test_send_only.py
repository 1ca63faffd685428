"""Send-only senders (``role = "send_only"``): config, bit-identical sharing, no receiving stages, determinism.

A send-only sender perceives and broadcasts like a sender but receives, decodes, fuses and tracks
nothing. Driven the same way (the ego by the planner on its own tracks, the senders by the oracle),
an episode with send-only senders must put the same bytes on the channel, deliver the same bytes to
the ego and give the ego the same fusion result, tracks, observations, rewards, infos and metrics,
bit for bit, as the same episode with full senders.
"""

from __future__ import annotations

import tomllib
from collections.abc import Iterator
from dataclasses import fields, is_dataclass
from typing import Any

import numpy as np
import pytest
from conftest import assert_identical

from refpts_env.agent_spec import AgentSpec
from refpts_env.comm.channel import Channel
from refpts_env.comm.receiver import Receiver
from refpts_env.config import ConfigError
from refpts_env.env import parallel_env
from refpts_env.fusion import RefPtsFusion
from refpts_env.policies import make_policy
from refpts_env.rollout import act, make_drivers, rollout
from refpts_env.scenario import load_scenario, scenario_path
from refpts_env.tracking import Tracker

FRAMES = 20
#: Short episodes: 20 frames after a 10 s warm-up.
SHORT: dict[str, Any] = {"duration_s": FRAMES / 5, "backend.sumo.warmup_s": 10.0}
SENDERS = ("sender1", "sender2", "sender3")
#: Keys of ``infos`` that only an agent with a fusion and a tracker has.
RECEIVER_INFO = ("fusion", "n_tracks")
#: Keys of ``infos["comm"]`` that only a receiver has: its joint detection's counts (sized-payload schemes).
RECEIVER_COMM = ("joint_added", "joint_remeasured", "joint_shared_objects")


# ---------------------------------------------------------------------- config
def test_unknown_role_names_the_field_and_lists_the_roles() -> None:
    allowed = "must be one of 'ego', 'sender', 'send_only'; got 'listener'"
    with pytest.raises(ConfigError, match=rf"^agents\.sender1\.role {allowed}$"):
        load_scenario("highway", **{"agents.sender1.role": "listener"})
    with pytest.raises(ConfigError, match=rf"^agents\.s\.role {allowed}$"):
        AgentSpec("s", role="listener")  # type: ignore[arg-type]
    with scenario_path("highway").open("rb") as f:
        data = tomllib.load(f)
    data["agents"][2]["role"] = "listener"
    with pytest.raises(ConfigError, match=rf"^scenario\.agents\[2\]\.role {allowed}$"):
        load_scenario(data)
    with pytest.raises(ConfigError, match=r"^agents\.s\.vtype must be one of 'car', 'truck'; got 'bus'$"):
        AgentSpec("s", vtype="bus")  # type: ignore[arg-type]


def test_senders_role_override_makes_every_sender_send_only() -> None:
    cfg = load_scenario("highway", **{"senders.role": "send_only"})
    assert [(a.role, a.receives) for a in cfg.agents] == [("ego", True)] + [("send_only", False)] * 3
    assert cfg.ego_indices == (0,)
    # senders.<field> still reaches them once they are send-only
    cfg2 = load_scenario(cfg, **{"senders.detector": "perfect"})
    assert [a.detector for a in cfg2.agents[1:]] == ["perfect"] * 3
    one = load_scenario("highway", **{"agents.sender2.role": "send_only"})
    assert [a.receives for a in one.agents] == [True, True, False, True]


def test_own_observation_policy_is_refused_for_a_send_only_agent() -> None:
    cfg = load_scenario("highway", **{"agents.sender1.role": "send_only"})
    with pytest.raises(ValueError, match=r"agent 'sender1' is send-only.*'oracle'"):
        make_policy("planner", cfg, "sender1")
    assert make_policy("oracle", cfg, "sender1") is not None
    assert make_policy("planner", cfg, "sender2") is not None  # a full sender may plan on its tracks
    gt = load_scenario(cfg, pipeline="ground_truth")  # there every agent observes ground truth
    assert make_policy("planner", gt, "sender1") is not None


# ---------------------------------------------------------------------- episodes
def _plain(x: Any) -> Any:
    """A record value as nested dicts/tuples of arrays and scalars (for :func:`assert_identical`)."""
    if is_dataclass(x) and not isinstance(x, type):
        return {f.name: _plain(getattr(x, f.name)) for f in fields(x)}
    if isinstance(x, (list, tuple)):
        return tuple(_plain(v) for v in x)
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    return x


def _episode(role: str, seed: int = 3, **over: Any) -> dict[str, Any]:
    """One short SUMO ``highway`` episode with every sender of ``role``; what it produced and which stages ran.

    The ego drives with the planner on its own tracks, the senders with the oracle. Captured per frame:
    the env's outputs, each agent's detections and sent messages, the ego's fusion result and tracks;
    and for the episode: every ``Channel.send`` / ``send_payload`` (sender and bytes), every receiver's
    inbox, and which fusion and tracker objects were called.
    """
    sends: list[tuple[int, Any]] = []
    inboxes: list[tuple[int | None, tuple[bytes, ...]]] = []
    fused_by: list[int] = []
    tracked_by: list[Tracker] = []
    send, send_payload, accept_many = Channel.send, Channel.send_payload, Receiver.accept_many
    fuse, update = RefPtsFusion.fuse, Tracker.update

    def _send(self: Channel, now: float, src: int, packets: Any, measured_at: float) -> None:
        sends.append((src, tuple(packets)))
        return send(self, now, src, packets, measured_at=measured_at)

    def _send_payload(self: Channel, now: float, src: int, payload: Any, measured_at: float) -> int:
        sends.append((src, payload.total_bytes))
        return send_payload(self, now, src, payload, measured_at=measured_at)

    def _accept_many(self: Receiver, packets: Any, now: float | None = None) -> Any:
        inboxes.append((self.own_id, tuple(packets)))
        return accept_many(self, packets, now=now)

    def _fuse(self: RefPtsFusion, *args: Any, **kwargs: Any) -> Any:
        fused_by.append(self.ego_index)
        return fuse(self, *args, **kwargs)

    def _update(self: Tracker, *args: Any, **kwargs: Any) -> Any:
        tracked_by.append(self)
        return update(self, *args, **kwargs)

    with pytest.MonkeyPatch.context() as mp:
        for cls, name, fn in (
            (Channel, "send", _send),
            (Channel, "send_payload", _send_payload),
            (Receiver, "accept_many", _accept_many),
            (RefPtsFusion, "fuse", _fuse),
            (Tracker, "update", _update),
        ):
            mp.setattr(cls, name, fn)
        env = parallel_env("highway", **{"senders.role": role}, **SHORT, **over)
        try:
            drivers = make_drivers(env, {a: "planner" if a == "ego" else "oracle" for a in env.possible_agents})
            obs, infos = env.reset(seed=seed)
            steps: list[Any] = [(obs, infos)]
            frames = [_frame(env)]
            while env.agents:
                steps.append(env.step(act(env, obs, drivers, {})))
                obs = steps[-1][0]
                frames.append(_frame(env))
            pipe = env.pipeline
            stages = {
                "receivers": [r is not None for r in pipe.receivers],
                "fusions": [f is not None for f in pipe.fusions],
                "trackers": [pipe.trackers.index(t) for t in tracked_by],
            }
            return {
                "steps": steps,
                "frames": frames,
                "metrics": env.episode_metrics(),
                "sends": sends,
                "inboxes": inboxes,
                "fused_by": fused_by,
                "stages": stages,
            }
        finally:
            env.close()


def _frame(env: Any) -> dict[str, Any]:
    """The parts of the current record the comparisons read."""
    rec = env.record
    ego = rec.agents[0]
    return {
        "world": _plain(rec.world.pos),
        "detections": [_plain(a.detections) for a in rec.agents],
        "sent": [_plain(a.sent) for a in rec.agents],
        "believed": [_plain(a.believed_pose) for a in rec.agents],
        "ego_received": _plain(ego.received),
        "ego_fused": _plain(ego.fused),
        "ego_tracks": _plain(ego.tracks),
        "others": [(a.received, a.fused, a.tracks) for a in rec.agents[1:]],
    }


def _without_receiver_infos(step: Any) -> Any:
    """A step's outputs with the senders' fusion, tracker and joint-detection infos removed (send-only: none)."""
    *head, infos = step

    def strip(agent: str, info: dict[str, Any]) -> dict[str, Any]:
        if agent == "ego":
            return info
        out = {k: v for k, v in info.items() if k not in RECEIVER_INFO}
        out["comm"] = {k: v for k, v in info["comm"].items() if k not in RECEIVER_COMM}
        return out

    return (*head, {a: strip(a, i) for a, i in infos.items()})


@pytest.fixture(scope="module")
def refpts_pair() -> Iterator[tuple[dict[str, Any], dict[str, Any]]]:
    """The default fusion (``refpts_vs``): the episode with full senders and with send-only senders."""
    yield _episode("sender"), _episode("send_only")


def _assert_same_for_the_ego(full: dict[str, Any], only: dict[str, Any]) -> None:
    assert len(full["steps"]) == len(only["steps"]) == FRAMES + 1
    assert_identical(full["sends"], only["sends"])  # the same bytes on the channel, sender by sender
    # The ego's inbox: the same packets, bit for bit, and only the ego decodes with send-only senders.
    assert_identical([p for rx, p in full["inboxes"] if rx == 0], [p for _, p in only["inboxes"]])
    assert {rx for rx, _ in only["inboxes"]} <= {0}
    for k, (a, b) in enumerate(zip(full["frames"], only["frames"], strict=True)):
        for key in ("world", "detections", "sent", "believed", "ego_received", "ego_fused", "ego_tracks"):
            assert_identical(a[key], b[key], f"frame {k} {key}")
    for k, (a, b) in enumerate(zip(full["steps"], only["steps"], strict=True)):
        a, b = _without_receiver_infos(a), _without_receiver_infos(b)
        obs_a, obs_b = a[0], b[0]
        assert_identical(obs_a["ego"], obs_b["ego"], f"step {k} ego obs")
        for s in SENDERS:  # a send-only sender observes its own state and no objects
            assert_identical(obs_a[s]["ego"], obs_b[s]["ego"], f"step {k} {s} own state")
            assert not obs_b[s]["mask"].any() and not obs_b[s]["objects"].any()
        assert_identical(a[1:], b[1:], f"step {k} rewards/terminations/truncations/infos")
    assert_identical(full["metrics"], only["metrics"])


def test_send_only_senders_give_the_ego_the_same_bytes_and_fusion_bit_for_bit(refpts_pair) -> None:
    full, only = refpts_pair
    _assert_same_for_the_ego(full, only)
    # The run exercised V2V: the ego received and fused other agents' points.
    assert sum(len(f["ego_received"]) for f in only["frames"]) > 2 * FRAMES
    assert any(f["ego_fused"]["from_v2v"].any() for f in only["frames"])


@pytest.mark.parametrize(
    "over", [{"fusion": "queries"}, {"fusion": "bev_sparse"}, {"backend": "highway_env"}], ids=lambda o: str(o)
)
def test_send_only_senders_are_bit_identical_for_queries_sized_payloads_and_highway_env(over: dict) -> None:
    _assert_same_for_the_ego(_episode("sender", **over), _episode("send_only", **over))


def test_send_only_senders_run_no_receiver_fusion_or_tracker(refpts_pair) -> None:
    full, only = refpts_pair
    assert full["stages"]["receivers"] == full["stages"]["fusions"] == [True] * 4
    assert only["stages"]["receivers"] == only["stages"]["fusions"] == [True, False, False, False]
    n = FRAMES + 1  # the reset frame and every step, every agent alive throughout
    assert sorted(full["fused_by"]) == sorted(list(range(4)) * n)
    assert only["fused_by"] == [0] * n and only["stages"]["trackers"] == [0] * n
    for f in only["frames"]:
        assert f["others"] == [((), None, None)] * 3
    # Their infos keep the complete comm counters (channel summary, links, rejections, payload bytes).
    for (_, *rest_full), (_, *rest_only) in zip(full["steps"][1:], only["steps"][1:], strict=True):
        for s in SENDERS:
            info_full, info_only = rest_full[-1][s], rest_only[-1][s]
            assert set(info_full) - set(info_only) == set(RECEIVER_INFO)
            assert_identical(info_full["comm"], info_only["comm"])


def test_send_only_episode_is_deterministic(refpts_pair) -> None:
    _, only = refpts_pair
    again = _episode("send_only")
    for key in ("steps", "sends", "inboxes", "fused_by", "metrics"):
        assert_identical(only[key], again[key], key)
    for a, b in zip(only["frames"], again["frames"], strict=True):
        assert_identical({k: v for k, v in a.items() if k != "others"}, {k: v for k, v in b.items() if k != "others"})
    other = _episode("send_only", seed=4)
    assert not np.array_equal(other["frames"][-1]["world"], only["frames"][-1]["world"])


def test_rollout_rows_name_each_agents_role() -> None:
    """A send-only sender's row says ``send_only``, a sender's ``sender``, the ego's ``ego``."""
    env = parallel_env("highway", **{"agents.sender1.role": "send_only"}, **SHORT)
    try:
        rows = rollout(env, "oracle", episodes=1, seed=0, evaluate_planning=False, all_agents=True)
    finally:
        env.close()
    roles = {r["agent"]: r["role"] for r in rows}
    assert roles == {"ego": "ego", "sender1": "send_only", "sender2": "sender", "sender3": "sender"}
