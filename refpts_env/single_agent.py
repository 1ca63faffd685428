"""The Gymnasium single-agent view: one agent learns, the others drive with a given policy.

:class:`RefPtsSingleAgentEnv` is a ``gymnasium.Env`` over the parallel env: the *learner*
(default: the scenario's first evaluated ego) acts through ``step``; every other connected agent
drives with ``others`` (default: the rule planner on its own fused tracks) and keeps sharing what
it perceives, so the learner's observation is the full cooperative-perception pipeline's. The
episode ends when the learner terminates (collision, off road, route done) or the scenario's
duration truncates it; the reward and ``info`` are the learner's (``info["episode_metrics"]`` at
the end).

Options: ``observation="dict"`` (the env's ``ego`` / ``objects`` / ``mask`` dict; SB3's
``MultiInputPolicy``) or ``"flat"`` (:func:`~refpts_env.wrappers.flatten_obs`); ``action``
``"native"`` (the scenario's interface), ``"normalized"`` (continuous scenarios: ``Box(-1, 1, (2,))``,
acceleration scaled to the braking limit below 0 and to the acceleration limit above it, then the
lane command) or ``"accel"`` (``Box(-1, 1, (1,))``: acceleration only, the lane kept).

:func:`register_envs` registers the Gymnasium ids :data:`ENV_IDS` (``import refpts_env`` does):
``gym.make("refpts/OccludedStop-v0", render_mode="rgb_array", fusion="none")``; keyword
arguments are the constructor's, scenario overrides included. :class:`GymPolicy` runs a model
trained on such an env (any observation/action wrappers included) in :func:`refpts_env.rollout`.

libsumo runs one simulation per process: a second SUMO env in the same process (check_env's
render-mode check, a synchronous vector env) runs over traci instead (about half the speed)
unless ``sumo_fallback_traci=False``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar, Literal

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from refpts_env.config import ConfigError
from refpts_env.env import RefPtsParallelEnv
from refpts_env.infos import without_nan
from refpts_env.rollout import PolicySpec, act, make_drivers
from refpts_env.scenario import ScenarioConfig, load_scenario
from refpts_env.wrappers import flat_space, flatten_obs

#: Registered ids: (id, scenario, backend).
ENV_IDS: tuple[tuple[str, str, str], ...] = (
    ("refpts/OccludedStop-v0", "occluded_stop", "sumo"),
    ("refpts/Intersection-v0", "intersection", "sumo"),
    ("refpts/Intersection-HighwayEnv-v0", "intersection", "highway_env"),
    ("refpts/Highway-v0", "highway", "sumo"),
    ("refpts/Highway-HighwayEnv-v0", "highway", "highway_env"),
    ("refpts/Merge-v0", "merge", "sumo"),
)

ObservationMode = Literal["dict", "flat"]
ActionMode = Literal["native", "normalized", "accel"]


class RefPtsSingleAgentEnv(gym.Env):
    """One learning agent in a scenario; the other agents drive with ``others``.

    Args:
        scenario: built-in name, TOML path, mapping or :class:`~refpts_env.scenario.ScenarioConfig`.
        agent: the learner (default: the first evaluated ego).
        others: policy of every other agent, or a mapping agent -> policy (unnamed ones get the
            planner); anything :func:`refpts_env.rollout` accepts.
        observation: ``"dict"`` or ``"flat"``.
        action: ``"native"``, ``"normalized"`` or ``"accel"`` (see the module docstring).
        render_mode: ``None`` or ``"rgb_array"``.
        sumo_fallback_traci: run over traci when another env already holds this process' libsumo.
        **overrides: scenario field overrides (``backend="highway_env"``, ``fusion="none"``, ...).
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(
        self,
        scenario: str | ScenarioConfig | Mapping[str, Any] = "occluded_stop",
        *,
        agent: str | None = None,
        others: PolicySpec | Mapping[str, PolicySpec] = "planner",
        observation: ObservationMode = "dict",
        action: ActionMode = "native",
        render_mode: str | None = None,
        sumo_fallback_traci: bool = True,
        **overrides: Any,
    ) -> None:
        self.cfg = load_scenario(scenario, **overrides)
        names = [a.name for a in self.cfg.agents]
        self.agent = agent if agent is not None else names[self.cfg.ego_indices[0] if self.cfg.ego_indices else 0]
        if self.agent not in names:
            raise ConfigError(f"agent: {self.agent!r} is not one of the scenario's agents {names}")
        if observation not in ("dict", "flat"):
            raise ConfigError(f"observation must be 'dict' or 'flat', got {observation!r}")
        if action not in ("native", "normalized", "accel"):
            raise ConfigError(f"action must be 'native', 'normalized' or 'accel', got {action!r}")
        if action == "normalized" and self.cfg.control.action != "continuous":
            raise ConfigError("action='normalized' needs a continuous scenario (control.action = 'continuous')")
        self.observation_mode, self.action_mode = observation, action
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": self.cfg.frame_hz}
        self._fallback = sumo_fallback_traci
        self._others_spec = others
        self.par_env = RefPtsParallelEnv(self.cfg, render_mode=render_mode)
        self._started = False
        obs_space = self.par_env.observation_space(self.agent)
        self.observation_space = obs_space if observation == "dict" else flat_space(obs_space)
        native = self.par_env.action_space(self.agent)
        self.action_space = native if action == "native" else spaces.Box(-1.0, 1.0, (1 if action == "accel" else 2,))
        self._drivers = make_drivers(self.par_env, self._others())
        self._obs: dict[str, Any] = {}

    def _others(self) -> dict[str, PolicySpec]:
        spec = self._others_spec
        rest = [a for a in self.par_env.possible_agents if a != self.agent]
        chosen = dict(spec) if isinstance(spec, Mapping) else dict.fromkeys(rest, spec)
        if self.agent in chosen:
            raise ConfigError(f"others: {self.agent!r} is the learner; it has no other policy")
        return {a: chosen.get(a, "planner") for a in rest}

    def _claim_simulator(self) -> None:
        """Before the first reset: another env holding libsumo moves this one to traci."""
        sumo = self.cfg.backend.sumo
        if self._started or not self._fallback or self.cfg.backend.kind != "sumo" or sumo.connection != "libsumo":
            return
        from refpts_env.backends.sumo.connection import LIBSUMO_SLOT

        if LIBSUMO_SLOT.owner() is not None:
            self.cfg = load_scenario(self.cfg, **{"backend.sumo.connection": "traci"})
            self.par_env = RefPtsParallelEnv(self.cfg, render_mode=self.render_mode)
            self._drivers = make_drivers(self.par_env, self._others())

    # ------------------------------------------------------------------ transforms
    def observation_from(self, obs: Mapping[str, np.ndarray]) -> Any:
        """The learner's dict observation as this env's observation (flattened for ``"flat"``)."""
        return dict(obs) if self.observation_mode == "dict" else flatten_obs(obs)

    def native_action(self, action: Any) -> Any:
        """This env's action as the scenario's (``"native"`` passes through)."""
        if self.action_mode == "native":
            return action
        c = self.cfg.control
        a = np.asarray(action, np.float64).reshape(-1)
        u = float(np.clip(a[0], -1.0, 1.0))
        accel = u * -c.accel_min if u < 0.0 else u * c.accel_max
        if self.action_mode == "accel":
            return c.make_action(accel, 0)
        return np.array([accel, np.clip(a[1], -1.0, 1.0)], np.float32)

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]:
        """Start an episode (same seed, same episode). ``options`` is unused."""
        super().reset(seed=seed)
        self._claim_simulator()
        self._started = True
        obs, infos = self.par_env.reset(seed=seed, options=options)
        if self.agent not in obs:
            raise RuntimeError(f"the learner {self.agent!r} is not in the simulation at reset (seed {seed})")
        for d in self._drivers.values():
            d.policy.reset()
        self._obs = obs
        return self.observation_from(obs[self.agent]), infos[self.agent]

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        """The learner acts, the others act with their policies; one frame."""
        env = self.par_env
        others = [a for a in env.live_agents if a != self.agent]
        actions = act(env, self._obs, self._drivers, {}, others)
        actions[self.agent] = self.native_action(action)
        obs, rew, term, trunc, infos = env.step(actions)
        self._obs = obs
        me = self.agent
        info = infos[me]
        if (term[me] or trunc[me]) and "episode_metrics" not in info:
            info["episode_metrics"] = without_nan(env.episode_metrics().get(me, {}))
        return self.observation_from(obs[me]), float(rew[me]), bool(term[me]), bool(trunc[me]), info

    def render(self) -> np.ndarray | None:
        """Bird's-eye RGB image of the first evaluated ego's view (``render_mode="rgb_array"``)."""
        return self.par_env.render()

    def close(self) -> None:
        """Release the simulator (idempotent)."""
        self.par_env.close()
        self._started = False

    def episode_metrics(self) -> dict[str, float]:
        """The learner's metrics of the episode so far (every recorder's)."""
        return self.par_env.episode_metrics().get(self.agent, {})


class GymPolicy:
    """A model trained on a Gymnasium env built on :class:`RefPtsSingleAgentEnv`, as a runner policy.

    The runner feeds every policy the parallel env's dict observation and takes the scenario's
    action; this adapter maps the observation the way ``env`` would (the single-agent env's
    ``observation`` mode, then every ``gymnasium.ObservationWrapper`` from the inside out) and
    the model's action back (every ``gymnasium.ActionWrapper`` from the outside in, then the
    ``action`` mode). Wrappers that keep running statistics (``NormalizeObservation``) are frozen
    while the adapter calls them. Wrappers that change observations without being
    ``ObservationWrapper``\\ s (frame stacking) are not supported.

    Args:
        model: an SB3-style model (``predict(obs, deterministic=True) -> (action, state)``) or
            a callable ``obs -> action``.
        env: the (wrapped) env it was trained on; only its wrappers' transforms are used.
        deterministic: passed to ``predict``.
    """

    def __init__(self, model: Any, env: gym.Env, deterministic: bool = True) -> None:
        if not isinstance(env.unwrapped, RefPtsSingleAgentEnv):
            raise TypeError(f"env must be built on RefPtsSingleAgentEnv, got {type(env.unwrapped).__name__}")
        self.model = model
        self.deterministic = deterministic
        self.base: RefPtsSingleAgentEnv = env.unwrapped
        chain = []
        e: Any = env
        while e is not self.base:
            chain.append(e)
            e = e.env
        self._chain = chain  # outermost first
        # Rows name the policy: the model's class (PPO), or a plain function's name.
        self.policy_label = getattr(model, "__qualname__", None) or type(model).__name__

    def observation(self, obs: Mapping[str, np.ndarray]) -> Any:
        """The dict observation as the model sees it."""
        x = self.base.observation_from(obs)
        for w in reversed(self._chain):
            if isinstance(w, gym.ObservationWrapper):
                frozen = getattr(w, "update_running_mean", None)
                if frozen is not None:
                    w.update_running_mean = False
                try:
                    x = w.observation(x)
                finally:
                    if frozen is not None:
                        w.update_running_mean = frozen
        return x

    def action(self, action: Any) -> Any:
        """The model's action as the scenario's."""
        for w in self._chain:
            if isinstance(w, gym.ActionWrapper):
                action = w.action(action)
        return self.base.native_action(action)

    def __call__(self, obs: Mapping[str, np.ndarray]) -> Any:
        x = self.observation(obs)
        if hasattr(self.model, "predict"):
            out = self.model.predict(x, deterministic=self.deterministic)
            a = out[0] if isinstance(out, tuple) else out
        else:
            a = self.model(x)
        a = self.action(a)
        return int(np.asarray(a).reshape(-1)[0]) if np.issubdtype(np.asarray(a).dtype, np.integer) else a

    def reset(self) -> None:
        """Recurrent models are not supported; nothing to forget."""


def register_envs() -> None:
    """Register :data:`ENV_IDS` with Gymnasium (idempotent)."""
    for env_id, scenario, backend in ENV_IDS:
        if env_id in gym.registry:
            continue
        gym.register(
            id=env_id,
            entry_point="refpts_env.single_agent:RefPtsSingleAgentEnv",
            kwargs={"scenario": scenario, "backend": backend},
        )


__all__ = ["ENV_IDS", "GymPolicy", "RefPtsSingleAgentEnv", "register_envs"]
