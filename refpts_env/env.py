"""The PettingZoo parallel environment: it only composes the pipeline stages.

One ``step`` is one frame (default 5 Hz = two 0.1 s simulation steps)::

    backend.step(actions)             -> WorldState      (ground truth)
    detector[i].detect(world, i)      -> own detections  (agent i's frame)
    policy[i].select(dets, budget)    -> what to share
    codec.encode(message)             -> packets (bytes)
    channel.send / deliver            -> delivered packets (delay, loss, capacity)
    receiver[j].accept(packet)        -> validated messages
    fusion[j].fuse(own, received)     -> fused reference points
    tracker[j].update(fused, t)       -> tracks -> observation of agent j

With ``perception.pipeline = "ground_truth"`` the observation is the objects within
range straight from ground truth (perfect perception).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from refpts_env.backends import AgentControl, Backend, make_backend
from refpts_env.config import ConfigError
from refpts_env.geometry import rotate_xy, world_to_local_xy, wrap_angle
from refpts_env.observation import EGO, EGO_FEATURES, JUNCTION_NONE, OBJ, OBJECT_FEATURES, observation_space
from refpts_env.pipeline import FramePipeline, FrameResult
from refpts_env.rng import SeedStreams
from refpts_env.scenario import ScenarioConfig, load_scenario
from refpts_env.types import ObjectSet, Pose, WorldState

#: Discrete meta-actions, in action-index order.
DISCRETE_ACTIONS: tuple[str, ...] = ("keep", "left", "right", "faster", "slower")


class RefPtsParallelEnv(ParallelEnv):
    """Closed-loop cooperative-driving env (PettingZoo ``ParallelEnv``).

    Args:
        scenario: built-in scenario name, TOML path, mapping or :class:`ScenarioConfig`.
        render_mode: ``None`` or ``"rgb_array"``.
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
        **overrides: Any,
    ) -> None:
        self.cfg: ScenarioConfig = load_scenario(scenario, **overrides)
        if render_mode not in (None, "rgb_array"):
            raise ConfigError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": self.cfg.frame_hz}
        self.possible_agents: list[str] = [a.name for a in self.cfg.agents]
        self.agents: list[str] = []
        self._index = {name: i for i, name in enumerate(self.possible_agents)}
        self._obs_spaces = {a: observation_space(self.cfg.observation) for a in self.possible_agents}
        self._act_spaces = {a: self._make_action_space() for a in self.possible_agents}
        self._pipeline = FramePipeline(self.cfg)  # validates detector profiles etc. up front
        self._backend: Backend | None = None
        self._seed_source: np.random.Generator | None = None
        self._world: WorldState | None = None
        self._frame_result: FrameResult | None = None
        self._frame = 0
        self._accel = np.zeros(len(self.possible_agents))
        self._prev_accel = np.zeros(len(self.possible_agents))
        self._prev_odo = np.zeros(len(self.possible_agents))
        self._alive = np.zeros(len(self.possible_agents), bool)
        self._episode_done = False
        self._closed = False

    # ------------------------------------------------------------------ spaces
    def _make_action_space(self) -> spaces.Space:
        c = self.cfg.control
        if c.action == "discrete":
            return spaces.Discrete(len(DISCRETE_ACTIONS))
        return spaces.Box(np.array([c.accel_min, -1.0], np.float32), np.array([c.accel_max, 1.0], np.float32))

    def observation_space(self, agent: str) -> spaces.Space:
        """The observation space of ``agent`` (the same object every call)."""
        return self._obs_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        """The action space of ``agent`` (the same object every call)."""
        return self._act_spaces[agent]

    # ------------------------------------------------------------------ episode
    @property
    def backend(self) -> Backend:
        """The traffic backend (created on first reset)."""
        if self._backend is None:
            self._backend = make_backend(self.cfg.backend, self.cfg.agents, self.cfg.sim_dt)
        return self._backend

    @property
    def world(self) -> WorldState:
        """Ground truth of the current frame (for metrics, oracles and rendering only)."""
        if self._world is None:
            raise RuntimeError("call reset() first")
        return self._world

    @property
    def frame_result(self) -> FrameResult:
        """Everything the pipeline produced this frame (detections, packets, fused points, tracks)."""
        if self._frame_result is None:
            raise RuntimeError("call reset() first")
        return self._frame_result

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
        self._world = world
        self._frame = 0
        self._episode_done = False
        n = len(self.possible_agents)
        self._accel = np.zeros(n)
        self._prev_accel = np.zeros(n)
        self._alive = world.agents.present.astype(bool).copy()
        self._prev_odo = world.agents.odometer.astype(np.float64).copy()
        self._pipeline.reset(streams, world)
        self._frame_result = self._pipeline.run(world, self._alive)
        self.agents = [a for a in self.possible_agents if self._alive[self._index[a]]]
        obs = {a: self._observe(self._index[a]) for a in self.agents}
        infos = {a: self._info(self._index[a]) for a in self.agents}
        return obs, infos

    def _control(self, actions: Mapping[str, Any]) -> AgentControl:
        c = self.cfg.control
        n = len(self.possible_agents)
        accel = np.zeros(n)
        lane = np.zeros(n, np.int8)
        for name, act in actions.items():
            if name not in self._index:
                raise KeyError(f"action for unknown agent {name!r}; agents: {self.possible_agents}")
            i = self._index[name]
            if not self._alive[i]:
                continue  # PettingZoo allows actions for agents that just finished; ignore them
            space = self._act_spaces[name]
            if c.action == "discrete":
                ok = np.ndim(act) == 0 and np.issubdtype(np.asarray(act).dtype, np.integer)
                if not ok or not 0 <= int(act) < space.n:
                    raise ValueError(f"action for {name!r} must be an int in [0, {space.n}), got {act!r}")
                kind = DISCRETE_ACTIONS[int(act)]
                accel[i] = {"faster": c.faster_accel, "slower": c.slower_accel}.get(kind, 0.0)
                lane[i] = {"left": 1, "right": -1}.get(kind, 0)
            else:
                try:
                    a = np.asarray(act, dtype=np.float64).reshape(-1)
                except (TypeError, ValueError):  # strings, ragged lists, None ...
                    a = np.full(0, np.nan)
                if a.shape != (2,) or not np.all(np.isfinite(a)):
                    raise ValueError(f"action for {name!r} must be 2 finite floats [accel, lane_cmd], got {act!r}")
                accel[i] = float(np.clip(a[0], c.accel_min, c.accel_max))
                lane[i] = 1 if a[1] > 0.5 else (-1 if a[1] < -0.5 else 0)
        return AgentControl(accel, lane)

    def step(self, actions: Mapping[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """Advance one frame. Returns PettingZoo's (obs, rewards, terminations, truncations, infos)."""
        if self._world is None or self._closed:
            raise RuntimeError("call reset() before step()")
        live = list(self.agents)
        if not live:
            raise RuntimeError("episode is over: every agent has terminated or been truncated; call reset()")
        control = self._control(actions)
        self._prev_accel = self._accel
        self._accel = np.where(self._alive, control.accel, 0.0)
        world = self.backend.step(control, self.cfg.steps_per_frame)
        self._world = world
        self._frame += 1
        ag = world.agents
        self._frame_result = self._pipeline.run(world, self._alive & ag.present.astype(bool))
        truncate_all = self._frame >= self.cfg.max_frames
        obs, rew, term, trunc, infos = {}, {}, {}, {}, {}
        r = self.cfg.reward
        for name in live:
            i = self._index[name]
            present = bool(ag.present[i])
            # SUMO removes a vehicle at the end of its route: gone *and* arrived is not a crash.
            done_route = bool(ag.route_done[i])
            collided = bool(ag.collided[i]) or not (present or done_route)
            offroad = present and not bool(ag.on_road[i])
            progress = float(ag.odometer[i] - self._prev_odo[i]) if present else 0.0
            vref = max(float(ag.speed_limit[i]) if present else 1.0, 1.0) * self.cfg.frame_dt
            jerk = (self._accel[i] - self._prev_accel[i]) / self.cfg.frame_dt
            rew[name] = float(
                r.progress * progress / vref
                + (r.collision if collided else 0.0)
                + (r.offroad if offroad else 0.0)
                - r.comfort * (self._accel[i] / 3.0) ** 2
                - r.jerk * (jerk / 10.0) ** 2
            )
            term[name] = collided or offroad or done_route
            trunc[name] = truncate_all and not term[name]
            obs[name] = self._observe(i) if present else self._empty_obs()
            infos[name] = self._info(i)
        self._prev_odo = ag.odometer.astype(np.float64).copy()
        for name in live:
            if term[name] or trunc[name]:
                i = self._index[name]
                self._alive[i] = False
                if term[name] and ag.present[i]:
                    self.backend.remove_agent(i)
        self.agents = [a for a in live if not (term[a] or trunc[a])]
        if not self.agents:
            self._episode_done = True
            metrics = self.episode_metrics()
            for name in live:
                infos[name]["episode_metrics"] = metrics.get(name, {})
        return obs, rew, term, trunc, infos

    # ------------------------------------------------------------------ observation
    def _empty_obs(self) -> dict[str, np.ndarray]:
        m = self.cfg.observation.max_objects
        return {
            "ego": np.zeros(len(EGO_FEATURES), np.float32),
            "objects": np.zeros((m, len(OBJECT_FEATURES)), np.float32),
            "mask": np.zeros(m, np.int8),
        }

    def _ego_vector(self, i: int, world: WorldState) -> np.ndarray:
        ag = world.agents
        row = int(world.agent_rows[i])
        ego = np.zeros(len(EGO_FEATURES), np.float32)
        ego[EGO["speed"]] = float(np.hypot(*world.vel[row]))
        ego[EGO["accel"]] = self._accel[i]
        ego[EGO["lane_index"]] = ag.lane_index[i]
        ego[EGO["num_lanes"]] = ag.num_lanes[i]
        ego[EGO["lane_width"]] = ag.lane_width[i]
        ego[EGO["lateral_offset"]] = ag.lateral_offset[i]
        ego[EGO["heading_error"]] = ag.heading_error[i]
        ego[EGO["dist_to_junction"]] = min(float(ag.dist_to_junction[i]), JUNCTION_NONE)
        ego[EGO["speed_limit"]] = ag.speed_limit[i]
        ego[EGO["on_road"]] = float(bool(ag.on_road[i]))
        return ego

    def _table(
        self,
        objects: ObjectSet | WorldState,
        pose: Pose,
        track_age: np.ndarray | None,
        exclude_row: int = -1,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Objects (world frame) as the padded table in the frame of ``pose``, nearest first.

        ``objects`` is a track set or the ground truth itself (both have ``pos``, ``vel``,
        ``size``, ``yaw``, ``cls``); ``exclude_row`` drops one row (the agent itself).
        """
        m = self.cfg.observation.max_objects
        table = np.zeros((m, len(OBJECT_FEATURES)), np.float32)
        mask = np.zeros(m, np.int8)
        if len(objects) == 0:
            return table, mask
        xy = world_to_local_xy(objects.pos[:, :2], pose)
        d = np.hypot(xy[:, 0], xy[:, 1])
        if exclude_row >= 0:
            d[exclude_row] = np.inf
        keep = np.flatnonzero(d <= self.cfg.observation.range_m)
        keep = keep[np.argsort(d[keep], kind="stable")][:m]
        k = keep.size
        table[:k, OBJ["x"]] = xy[keep, 0]
        table[:k, OBJ["y"]] = xy[keep, 1]
        v = rotate_xy(objects.vel[keep], -pose.yaw)
        table[:k, OBJ["vx"]] = v[:, 0]
        table[:k, OBJ["vy"]] = v[:, 1]
        table[:k, OBJ["length"]] = objects.size[keep, 0]
        table[:k, OBJ["width"]] = objects.size[keep, 1]
        table[:k, OBJ["yaw"]] = wrap_angle(objects.yaw[keep] - pose.yaw)
        table[:k, OBJ["score"]] = objects.score[keep] if isinstance(objects, ObjectSet) else 1.0
        table[:k, OBJ["cls"]] = objects.cls[keep]
        if track_age is not None:
            table[:k, OBJ["track_age"]] = track_age[keep]
        mask[:k] = 1
        return table, mask

    def _observe(self, i: int) -> dict[str, np.ndarray]:
        fr = self.frame_result
        if fr.tracks is None:  # ground-truth pipeline: perfect perception in the true frame
            return self._ground_truth_observation(i)
        tr = fr.tracks[i]
        table, mask = self._table(tr.objects, fr.believed_poses[i], tr.age_s)
        return {"ego": self._ego_vector(i, self.world), "objects": table, "mask": mask}

    def _ground_truth_observation(self, i: int) -> dict[str, np.ndarray]:
        world = self.world
        row = int(world.agent_rows[i])
        if row < 0:
            return self._empty_obs()
        table, mask = self._table(world, world.agent_pose(i), None, exclude_row=row)
        return {"ego": self._ego_vector(i, world), "objects": table, "mask": mask}

    def oracle_observation(self, agent: str) -> dict[str, np.ndarray]:
        """The observation ``agent`` would have with perfect perception (for the oracle planner)."""
        return self._ground_truth_observation(self._index[agent])

    def _info(self, i: int) -> dict[str, Any]:
        world = self.world
        ag = world.agents
        present = bool(ag.present[i])
        row = int(world.agent_rows[i])
        info: dict[str, Any] = {
            "time": float(world.time),
            "frame": self._frame,
            "speed": float(np.hypot(*world.vel[row])) if present else 0.0,
            "lane": int(ag.lane_index[i]) if present else -1,
            "collision": bool(ag.collided[i]),
            "on_road": bool(ag.on_road[i]) if present else False,
            "odometer": float(ag.odometer[i]) if present else float(self._prev_odo[i]),
        }
        info.update(self.frame_result.agent_info(i))
        return info

    # ------------------------------------------------------------------ metrics & rendering
    def record_plan(self, agent: str, plan: np.ndarray | None) -> None:
        """Tell the env the trajectory ``agent``'s policy planned this frame (agent frame; drawn by render)."""
        self._pipeline.set_plan(self._index[agent], plan)

    def episode_metrics(self) -> dict[str, dict[str, float]]:
        """Per evaluated ego: tracking, detection and communication metrics of the episode so far."""
        return self._pipeline.episode_metrics()

    def render(self, mode: str | None = None) -> np.ndarray | None:
        """Bird's-eye RGB image (H, W, 3) uint8 of the first evaluated ego's view."""
        mode = mode or self.render_mode
        if mode is None:
            return None
        if mode != "rgb_array":
            raise ValueError(f"unsupported render mode {mode!r}; use 'rgb_array'")
        from refpts_env.render import render_frame

        return render_frame(self, self._pipeline.first_ego)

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
        self._world = None
        self.agents = []


def parallel_env(
    scenario: str | ScenarioConfig | Mapping[str, Any] = "highway", render_mode: str | None = None, **overrides: Any
) -> RefPtsParallelEnv:
    """Make the PettingZoo parallel env for a scenario.

    Example:
        >>> env = parallel_env("highway", backend="sumo", fusion="refpts_v", duration_s=20)
        >>> obs, infos = env.reset(seed=0)
    """
    return RefPtsParallelEnv(scenario, render_mode=render_mode, **overrides)
