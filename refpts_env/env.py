"""The PettingZoo parallel environment: it composes the pipeline stages and nothing else.

One ``step`` is one frame (default 5 Hz = two 0.1 s simulation steps)::

    backend.step(actions)             -> WorldState      (ground truth)
    detector[i].detect(world, i)      -> own detections  (agent i's frame)
    policy[i].select(dets, budget)    -> what to share
    codec.encode(message)             -> packets (bytes)
    channel.send / deliver            -> delivered packets (delay, loss, capacity)
    receiver[j].accept_many(packets)  -> validated messages
    fusion[j].fuse(own, received)     -> fused reference points
    tracker[j].update(fused, t)       -> tracks
    frame record                      -> recorders, observation, reward, infos, render

The pipeline returns a :class:`~refpts_env.frame.FrameRecord`; the observation
(:func:`refpts_env.observation.observe`), the reward and terminations (:mod:`refpts_env.reward`),
the infos (:func:`refpts_env.infos.agent_info`), the metrics (:mod:`refpts_env.metrics.recorders`)
and the picture (:func:`refpts_env.render.render_frame`) are functions of records.

With ``perception.pipeline = "ground_truth"`` the observation is the objects within range
straight from ground truth (perfect perception).

With ``fixed_agents=True`` every possible agent stays in ``agents`` until the episode ends (the
shape SuperSuit, SB3, CleanRL and RLlib's wrappers expect): an agent that has finished, or was
never in the simulation, observes zeros, earns 0 and is flagged ``infos[agent]["active"] = False``;
its own termination or truncation is reported in ``infos[agent]["terminated"]`` /
``["truncated"]`` on the step it happens; the flags ``step`` returns stay False until every agent
is done, and then are all ``truncated`` (the time limit ended the episode) or all ``terminated``.
:meth:`RefPtsParallelEnv.state` is the global state for centralized critics.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from refpts_env.backends import AgentControl, Backend, make_backend
from refpts_env.config import ConfigError
from refpts_env.control import DISCRETE_ACTIONS
from refpts_env.frame import Decision, FrameRecord
from refpts_env.infos import agent_info, without_nan
from refpts_env.metrics.recorders import RecorderSet
from refpts_env.observation import empty_observation, ground_truth_observation, observation_space, observe
from refpts_env.pipeline import FramePipeline
from refpts_env.reward import outcome, reward
from refpts_env.rng import SeedStreams
from refpts_env.scenario import ScenarioConfig, load_scenario
from refpts_env.types import LaneGeometry, WorldState
from refpts_env.wrappers import flat_space, flatten_obs


class RefPtsParallelEnv(ParallelEnv):
    """Closed-loop cooperative-driving env (PettingZoo ``ParallelEnv``).

    Args:
        scenario: built-in scenario name, TOML path, mapping or :class:`ScenarioConfig`.
        render_mode: ``None`` or ``"rgb_array"``.
        fixed_agents: keep every possible agent in ``agents`` until the episode ends (finished
            agents observe zeros and earn 0, flagged in infos; see the module docstring).
        **overrides: scenario field overrides (see :func:`refpts_env.scenario.load_scenario`).
    """

    metadata: ClassVar[dict[str, Any]] = {
        "name": "refpts_env_v0",
        "render_modes": ["rgb_array"],
        "render_fps": 5,
        "is_parallelizable": True,
    }

    def __init__(
        self,
        scenario: str | ScenarioConfig | Mapping[str, Any] = "highway",
        render_mode: str | None = None,
        *,
        fixed_agents: bool = False,
        **overrides: Any,
    ) -> None:
        self.cfg: ScenarioConfig = load_scenario(scenario, **overrides)
        self.fixed_agents = bool(fixed_agents)
        if render_mode not in (None, "rgb_array"):
            raise ConfigError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": self.cfg.frame_hz}
        self.possible_agents: list[str] = [a.name for a in self.cfg.agents]
        self.agents: list[str] = []
        self._index = {name: i for i, name in enumerate(self.possible_agents)}
        max_age = self.cfg.max_frames * self.cfg.frame_dt  # no track outlives the episode
        self._obs_spaces = {
            a: observation_space(self.cfg.observation, self.cfg.control, max_age) for a in self.possible_agents
        }
        self._state_space: spaces.Box | None = None
        self._act_spaces = {a: self.cfg.control.action_space() for a in self.possible_agents}
        # decode() of each discrete action, for plain-int actions (decode is a pure function of it).
        ctl = self.cfg.control
        self._discrete = tuple(ctl.decode(k) for k in range(len(DISCRETE_ACTIONS))) if ctl.action == "discrete" else ()
        self._pipeline = FramePipeline(self.cfg)
        self._recorders = RecorderSet(self.cfg)
        self._backend: Backend | None = None
        self._seed_source: np.random.Generator | None = None
        self._record: FrameRecord | None = None
        self._plans: dict[int, tuple[np.ndarray | None, np.ndarray | None]] = {}
        self._alive = np.zeros(len(self.possible_agents), bool)
        self._closed = False

    # ------------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> spaces.Space:
        """The observation space of ``agent`` (the same object every call)."""
        return self._obs_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        """The action space of ``agent`` (the same object every call)."""
        return self._act_spaces[agent]

    @property
    def state_space(self) -> spaces.Box:
        """The space of :meth:`state`: every possible agent's flat ground-truth observation, concatenated."""
        if self._state_space is None:
            one = flat_space(self._obs_spaces[self.possible_agents[0]])
            n = len(self.possible_agents)
            self._state_space = spaces.Box(np.tile(one.low, n), np.tile(one.high, n), (n * one.shape[0],), np.float32)
        return self._state_space

    def state(self) -> np.ndarray:
        """Global state of the current frame, for centralized critics (MAPPO-style), never for acting.

        Per possible agent, in ``possible_agents`` order, its observation with perfect perception
        (:meth:`oracle_observation`: own state and the ground-truth objects within range)
        flattened by :func:`~refpts_env.wrappers.flatten_obs`; zeros for an agent that is not in
        the simulation. float32 ``(len(possible_agents) * flat_size,)``, in :attr:`state_space`.
        """
        rec, ocfg = self.record, self.cfg.observation
        return np.concatenate(
            [flatten_obs(ground_truth_observation(ocfg, rec, i)) for i in range(len(self.possible_agents))]
        )

    # ------------------------------------------------------------------ state
    @property
    def backend(self) -> Backend:
        """The traffic backend (created on first reset)."""
        if self._backend is None:
            self._backend = make_backend(self.cfg.backend, self.cfg.agents, self.cfg.sim_dt)
        return self._backend

    @property
    def record(self) -> FrameRecord:
        """The record of the current frame: ground truth and everything each stage produced."""
        if self._record is None:
            raise RuntimeError("call reset() first")
        return self._record

    @property
    def world(self) -> WorldState:
        """Ground truth of the current frame (for metrics, oracles and rendering only)."""
        return self.record.world

    @property
    def pipeline(self) -> FramePipeline:
        """The stage objects (detectors, codec, channel, receivers, fusions, trackers), for tools and benchmarks.

        Reading them is fine; changing them mid-episode changes the run.
        """
        return self._pipeline

    @property
    def recorders(self) -> RecorderSet:
        """The metric recorders this env feeds (``metrics.recorders``), for tools and benchmarks."""
        return self._recorders

    @property
    def live_agents(self) -> list[str]:
        """The agents still driving: ``agents``, less (with ``fixed_agents``) those that have finished."""
        if not self.fixed_agents:
            return list(self.agents)
        return [a for a in self.agents if self._alive[self._index[a]]]

    @property
    def ego_agents(self) -> list[str]:
        """The evaluated egos (``role = "ego"``), in ``possible_agents`` order."""
        return [self.possible_agents[i] for i in self.cfg.ego_indices]

    def static_map(self) -> LaneGeometry:
        """The road: lane centre lines and widths (world frame), for drawing."""
        return self.backend.lane_geometry()

    # ------------------------------------------------------------------ episode
    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """Start an episode. Same seed, same episode, bit for bit.

        Args:
            seed: root seed; ``None`` draws the next seed from the env's own seed source
                (itself seeded by the last explicit seed, or by OS entropy if none was given).
            options: unused (accepted for API compatibility).
        """
        if seed is not None:
            if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
                raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
            self._seed_source = np.random.default_rng(int(seed))
            root = int(seed)
        else:
            if self._seed_source is None:
                self._seed_source = np.random.default_rng()
            root = int(self._seed_source.integers(0, 2**31 - 1))
        self._closed = False
        streams = SeedStreams(root)
        self.seed_used = root
        try:
            world = self.backend.reset(streams.int_seed("traffic"))
        except Exception:
            self._discard_backend()
            raise
        self._alive = world.agents.present.astype(bool).copy()
        self._plans = {}
        self._pipeline.reset(streams)
        self._record = self._pipeline.run(0, world, self._alive, [None] * len(self.possible_agents))
        self._recorders.reset(root)
        self._recorders.observe(self._record)
        self.agents = [a for a in self.possible_agents if self.fixed_agents or self._alive[self._index[a]]]
        obs = {a: self._observe(self._index[a]) for a in self.agents}
        infos = {a: agent_info(self._record, self._index[a], 0.0) for a in self.agents}
        if self.fixed_agents:
            for a in self.agents:
                infos[a].update(active=bool(self._alive[self._index[a]]), terminated=False, truncated=False)
        return obs, infos

    def _decisions(self, actions: Mapping[str, Any]) -> tuple[AgentControl, list[Decision | None]]:
        """Decode the actions of the live agents; the control for the backend and each agent's decision."""
        c = self.cfg.control
        n = len(self.possible_agents)
        accel = np.zeros(n)
        lane = np.zeros(n, np.int8)
        index, discrete = self._index, self._discrete
        alive = self._alive.tolist()  # (Python bools: no numpy scalar per agent and test)
        for name, act in actions.items():
            i = index.get(name)
            if i is None:
                raise KeyError(f"action for unknown agent {name!r}; agents: {self.possible_agents}")
            if not alive[i]:
                continue  # PettingZoo allows actions for agents that just finished; ignore them
            if (type(act) is int or isinstance(act, np.integer)) and 0 <= act < len(discrete):
                accel[i], lane[i] = discrete[act]  # = c.decode(act, name), looked up
            else:
                accel[i], lane[i] = c.decode(act, name)
        t = self.record.time
        decisions: list[Decision | None] = [None] * n
        plans, accels, lanes = self._plans, accel.tolist(), lane.tolist()  # (the values float() and int() give)
        for i in range(n):
            if alive[i]:
                plan, ref = plans.get(i, (None, None))
                decisions[i] = Decision.new(t, accels[i], lanes[i], plan, ref)
        self._plans = {}
        return AgentControl(accel, lane), decisions

    def step(self, actions: Mapping[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """Advance one frame. Returns PettingZoo's (obs, rewards, terminations, truncations, infos)."""
        if self._record is None or self._closed:
            raise RuntimeError("call reset() before step()")
        if not self.agents:
            raise RuntimeError("episode is over: every agent has terminated or been truncated; call reset()")
        live = [a for a in self.agents if self._alive[self._index[a]]] if self.fixed_agents else list(self.agents)
        control, decisions = self._decisions(actions)
        world = self.backend.step(control, self.cfg.steps_per_frame)
        prev = self._record
        self._record = rec = self._pipeline.run(
            prev.index + 1, world, self._alive & world.agents.present.astype(bool), decisions
        )
        self._recorders.observe(rec)
        truncate_all = rec.index >= self.cfg.max_frames
        obs, rew, term, trunc, infos = {}, {}, {}, {}, {}
        for name in live:
            i = self._index[name]
            out = outcome(prev, rec, i)
            rew[name] = reward(self.cfg.reward, self.cfg.frame_dt, prev, rec, i, out)
            term[name] = out.terminated
            trunc[name] = truncate_all and not term[name]
            obs[name] = self._observe(i)
            infos[name] = agent_info(rec, i, float(prev.columns().odometer[i]))
        for name in live:
            if term[name] or trunc[name]:
                i = self._index[name]
                self._alive[i] = False
                if term[name] and world.agents.present[i]:
                    self.backend.remove_agent(i)
        if self.fixed_agents:
            return self._fixed_outputs(prev, live, (obs, rew, term, trunc, infos), truncate_all)
        self.agents = [a for a in live if not (term[a] or trunc[a])]
        if not self.agents:
            metrics = self.episode_metrics()
            for name in live:
                infos[name]["episode_metrics"] = without_nan(metrics.get(name, {}))
        return obs, rew, term, trunc, infos

    def _fixed_outputs(
        self, prev: FrameRecord, live: list[str], out: tuple[dict, dict, dict, dict, dict], truncate_all: bool
    ) -> tuple[dict, dict, dict, dict, dict]:
        """``step``'s results with ``fixed_agents``: every possible agent, finished ones as zeros, flags at the end."""
        obs, rew, term, trunc, infos = out
        rec = self.record
        for name in self.possible_agents:
            i = self._index[name]
            if name in obs:
                infos[name].update(active=True, terminated=term[name], truncated=trunc[name])
                continue
            obs[name] = empty_observation(self.cfg.observation)  # the agent is gone (or never came)
            rew[name] = 0.0
            infos[name] = agent_info(rec, i, float(prev.columns().odometer[i]))
            infos[name].update(active=False, terminated=False, truncated=False)
        done = not self._alive.any()
        names = self.possible_agents
        term = {a: done and not truncate_all for a in names}
        trunc = {a: done and truncate_all for a in names}
        obs, rew, infos = ({a: d[a] for a in names} for d in (obs, rew, infos))
        if done:
            self.agents = []
            metrics = self.episode_metrics()
            for name in names:
                infos[name]["episode_metrics"] = without_nan(metrics.get(name, {}))
        return obs, rew, term, trunc, infos

    def _observe(self, i: int) -> dict[str, np.ndarray]:
        return observe(self.cfg.observation, self.record, i)

    def oracle_observation(self, agent: str) -> dict[str, np.ndarray]:
        """The observation ``agent`` would have with perfect perception (for the oracle planner)."""
        return ground_truth_observation(self.cfg.observation, self.record, self._index[agent])

    # ------------------------------------------------------------------ metrics & rendering
    def record_plan(self, agent: str, plan: np.ndarray | None, reference: np.ndarray | None = None) -> None:
        """Tell the env what ``agent``'s policy planned on the current frame (before the next ``step``).

        Args:
            agent: the agent.
            plan: ``(K, 2)`` waypoints in the agent frame (None: no plan).
            reference: the reference (oracle) plan from the same state, for the planning metrics.

        The next frame's record carries them in its :class:`~refpts_env.frame.Decision`; the
        planning recorder scores them and the renderer draws the plan.
        """
        as_arr = None if plan is None else np.asarray(plan, dtype=np.float64)
        ref = None if reference is None else np.asarray(reference, dtype=np.float64)
        self._plans[self._index[agent]] = (as_arr, ref)

    def episode_metrics(self) -> dict[str, dict[str, float]]:
        """Per evaluated ego: every recorder's metrics of the episode so far (``metrics.recorders``)."""
        return self._recorders.summary()

    def render(self, mode: str | None = None) -> np.ndarray | None:
        """Bird's-eye RGB image (H, W, 3) uint8 of the first evaluated ego's view."""
        mode = mode or self.render_mode
        if mode is None:
            return None
        if mode != "rgb_array":
            raise ValueError(f"unsupported render mode {mode!r}; use 'rgb_array'")
        from refpts_env.render import render_frame

        agent = self.cfg.ego_indices[0] if self.cfg.ego_indices else 0
        return render_frame(self.record, self.static_map(), agent, title=self.cfg.name)

    def _discard_backend(self) -> None:
        if self._backend is not None:
            try:
                self._backend.close()
            finally:
                self._backend = None

    def close(self) -> None:
        """Release the simulator. Idempotent; the env can be reset again afterwards."""
        self._discard_backend()
        self._closed = True
        self._record = None
        self.agents = []


def parallel_env(
    scenario: str | ScenarioConfig | Mapping[str, Any] = "highway",
    render_mode: str | None = None,
    *,
    fixed_agents: bool = False,
    **overrides: Any,
) -> RefPtsParallelEnv:
    """Make the PettingZoo parallel env for a scenario.

    Args:
        scenario: built-in scenario name, TOML path, mapping or :class:`ScenarioConfig`.
        render_mode: ``None`` or ``"rgb_array"``.
        fixed_agents: keep every possible agent in the episode until it ends (for SuperSuit,
            SB3, CleanRL and RLlib; see :class:`RefPtsParallelEnv`).
        **overrides: scenario field overrides.

    Example:
        >>> env = parallel_env("highway", backend="sumo", fusion="refpts_v", duration_s=20)
        >>> obs, infos = env.reset(seed=0)
    """
    return RefPtsParallelEnv(scenario, render_mode=render_mode, fixed_agents=fixed_agents, **overrides)
