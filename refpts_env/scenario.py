"""Scenario configuration: one frozen dataclass tree, loaded from TOML, overridable by keyword.

A scenario names its connected agents, the traffic backend and its traffic, the
duration, and the config of every pipeline stage. ``load_scenario("highway",
fusion={"method": "refpts_v"}, channel__capacity_bps=1e6)`` returns a validated
:class:`ScenarioConfig`; unknown keys raise :class:`~refpts_env.config.ConfigError`
naming the key.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any, Literal

from refpts_env.agent_spec import AgentSpec
from refpts_env.backends import BACKENDS
from refpts_env.backends.highway import HighwayEnvConfig
from refpts_env.backends.sumo import SumoConfig
from refpts_env.comm.channel import ChannelConfig
from refpts_env.comm.codec import CodecConfig
from refpts_env.comm.policy import PolicyConfig
from refpts_env.config import ConfigError, build, check_choice, check_range, override
from refpts_env.control import ControlConfig
from refpts_env.fusion import FusionConfig
from refpts_env.metrics.detection import DetectionMatchConfig
from refpts_env.metrics.planning import PlanningMetricsConfig
from refpts_env.metrics.safety import SafetyConfig
from refpts_env.metrics.tracking import TrackingEvalConfig
from refpts_env.observation import ObservationConfig
from refpts_env.perception import DetectorConfig, LocalizationConfig, get_profile
from refpts_env.perception.queries import QueryPerceptionConfig
from refpts_env.reward import RewardConfig
from refpts_env.tracking import TrackerConfig

#: Scenarios shipped with the package (``scenarios/*.toml``).
BUILTIN_SCENARIOS: tuple[str, ...] = ("highway", "merge", "intersection", "occluded_stop")


@dataclass(frozen=True)
class BackendSpec:
    """Which traffic simulator runs the scenario, and its settings.

    Attributes:
        kind: ``"sumo"`` (libsumo/traci) or ``"highway_env"``.
        sumo: SUMO settings (required when the scenario can run on SUMO).
        highway_env: highway-env settings (only for scenarios highway-env can express).
    """

    kind: str = "sumo"
    sumo: SumoConfig | None = None
    highway_env: HighwayEnvConfig | None = None

    def __post_init__(self) -> None:
        check_choice("backend.kind", self.kind, BACKENDS)
        if getattr(self, self.kind) is None:
            raise ConfigError(f"backend.kind is {self.kind!r} but this scenario has no [backend.{self.kind}] table")

    @property
    def settings(self) -> SumoConfig | HighwayEnvConfig:
        """The settings of the selected backend (the table named by :attr:`kind`)."""
        return getattr(self, self.kind)


@dataclass(frozen=True)
class PerceptionConfig:
    """Perception stage.

    Attributes:
        pipeline: ``"ground_truth"`` = perfect perception (objects within the observation
            range straight from ground truth; no detectors, V2V, fusion or tracking),
            ``"full"`` = detectors -> V2V -> fusion -> tracker -> observation.
        profiles: extra or replacing detector profiles by name (agents refer to them).
        localization: each agent's own pose error.
        queries: query perception (``[perception.queries]``): every sensor agent's detections come from
            a simulated backbone and its model's trained scoring head, and the ego's head rescores fused
            queries (needs torch, the ``learn`` extra); None = the profiles' own detectors.
    """

    pipeline: Literal["ground_truth", "full"] = "full"
    profiles: dict[str, DetectorConfig] = field(default_factory=dict)
    localization: LocalizationConfig = field(default_factory=LocalizationConfig)
    queries: QueryPerceptionConfig | None = None


@dataclass(frozen=True)
class CommConfig:
    """V2V communication stage.

    Attributes:
        enabled: if false, nothing is sent (every fusion variant degrades to ``none``).
        match_fusion: senders share what the fusion method uses: nothing for ``none``,
            positions for ``refpts``, + velocity for ``refpts_v``, + size for ``refpts_s``,
            both for ``refpts_vs`` and ``late`` (the policy's ``level`` / ``adaptive_levels``
            are capped accordingly), so bytes per frame are those of the method. Set false to
            send ``policy.level`` whatever the receivers use.
        codec: wire format.
        channel: radio link.
        policy: what each sender shares.
        fusion_deadline_s: how long after a frame's messages are sent the receivers wait for
            them before fusing (they fuse what arrived by then; later packets count as expired
            unless they are still young enough for the next frame), in the same frame. Below the
            frame period.
    """

    enabled: bool = True
    match_fusion: bool = True
    codec: CodecConfig = field(default_factory=CodecConfig)
    channel: ChannelConfig = field(default_factory=ChannelConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    fusion_deadline_s: float = 0.05

    def __post_init__(self) -> None:
        check_range("comm.fusion_deadline_s", self.fusion_deadline_s, 0.0, 10.0)
        if self.codec.max_payload_bytes > self.channel.max_payload_bytes:
            raise ConfigError(
                f"comm.codec.max_payload_bytes ({self.codec.max_payload_bytes}) exceeds the channel's "
                f"comm.channel.max_payload_bytes ({self.channel.max_payload_bytes}): every packet would be refused"
            )


@dataclass(frozen=True)
class MetricsConfig:
    """What the env records for evaluation (the recorders and their settings).

    Attributes:
        recorders: which recorders of :data:`refpts_env.metrics.recorders.RECORDERS` run, in
            this order (their metrics appear in ``episode_metrics`` and in the runner's rows).
        eval_range_m: ground truth within this distance of an evaluated ego is scored.
        tracking: nuScenes tracking evaluation settings.
        detection: matching of the fused detections (before tracking) to ground truth.
        safety: closed-loop safety settings.
        planning: planning-metric settings.
    """

    recorders: tuple[str, ...] = ("safety", "tracking", "detection", "comm", "fusion", "planning")
    eval_range_m: float = 50.0
    tracking: TrackingEvalConfig = field(default_factory=TrackingEvalConfig)
    detection: DetectionMatchConfig = field(default_factory=DetectionMatchConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    planning: PlanningMetricsConfig = field(default_factory=PlanningMetricsConfig)

    def __post_init__(self) -> None:
        from refpts_env.metrics.recorders import RECORDERS  # the registry imports this module's users

        check_range("metrics.eval_range_m", self.eval_range_m, 1.0, 500.0)
        for k, name in enumerate(self.recorders):
            check_choice(f"metrics.recorders[{k}]", name, RECORDERS)
        if len(set(self.recorders)) != len(self.recorders):
            raise ConfigError(f"metrics.recorders: names must be unique, got {list(self.recorders)}")


@dataclass(frozen=True)
class ScenarioConfig:
    """A complete scenario: traffic, agents, and every pipeline stage.

    Attributes:
        name: scenario name.
        description: one line for humans.
        duration_s: episode length; agents are truncated after it.
        sim_dt: simulation step, seconds.
        frame_hz: perception/communication/decision rate; one ``env.step`` is one frame.
        backend: traffic simulator and its traffic.
        agents: connected vehicles (``possible_agents`` in this order).
        control: action interface.
        observation: observation table size.
        reward: reward weights.
        perception: detectors and localization.
        comm: codec, channel and sharing policy.
        fusion: fusion method and its settings.
        tracker: multi-object tracker.
        planner: settings of the built-in rule planner and oracle (``refpts_agents.PlannerConfig``
            fields), validated when a planner is built for this scenario: the env itself runs no
            planner.
        metrics: evaluation settings.
    """

    name: str
    backend: BackendSpec
    agents: tuple[AgentSpec, ...]
    description: str = ""
    duration_s: float = 30.0
    sim_dt: float = 0.1
    frame_hz: float = 5.0
    control: ControlConfig = field(default_factory=ControlConfig)
    observation: ObservationConfig = field(default_factory=ObservationConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    comm: CommConfig = field(default_factory=CommConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    planner: dict[str, Any] = field(default_factory=dict)
    metrics: MetricsConfig = field(default_factory=MetricsConfig)

    def __post_init__(self) -> None:
        check_range("duration_s", self.duration_s, 0.1, 3600.0)
        check_range("sim_dt", self.sim_dt, 0.01, 1.0)
        check_range("frame_hz", self.frame_hz, 0.1, 50.0)
        ratio = 1.0 / (self.frame_hz * self.sim_dt)
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ConfigError(
                f"frame_hz ({self.frame_hz}) must divide the simulation rate 1/sim_dt ({1 / self.sim_dt:g} Hz)"
            )
        if not self.agents:
            raise ConfigError("agents: a scenario needs at least one connected agent")
        names = [a.name for a in self.agents]
        if len(set(names)) != len(names):
            raise ConfigError(f"agents: names must be unique, got {names}")
        if len(self.agents) > 64:
            raise ConfigError(f"agents: at most 64 connected agents, got {len(self.agents)}")
        for a in self.agents:
            self.detector_config(a.detector)  # every agent's profile exists
            bad = sorted(set(a.spawn_by_backend) - set(BACKENDS))
            if bad:
                raise ConfigError(
                    f"agents.spawn_by_backend of {a.name!r}: unknown backend {bad[0]!r}; known: {', '.join(BACKENDS)}"
                )
        if self.comm.fusion_deadline_s >= self.frame_dt:
            raise ConfigError(
                f"comm.fusion_deadline_s ({self.comm.fusion_deadline_s}) must be below the frame period "
                f"({self.frame_dt:g} s): receivers fuse within the frame their messages were sent in"
            )
        q = self.perception.queries
        if q is not None and self.comm.enabled and self.comm.policy.min_score < q.det_threshold:
            raise ConfigError(
                f"comm.policy.min_score ({self.comm.policy.min_score:g}) is below perception.queries.det_threshold "
                f"({q.det_threshold:g}): senders would share their whole query pool as reference points"
            )

    def detector_config(self, name: str) -> DetectorConfig:
        """The detector profile ``name``: the scenario's own ``[perception.profiles]`` first, then the built-ins.

        Raises:
            ConfigError: naming the profile, if neither has it.
        """
        custom = self.perception.profiles
        if name in custom:
            return custom[name]
        try:
            return get_profile(name)
        except ConfigError as e:
            raise ConfigError(f"agents.detector: {e}") from e

    @property
    def ego_indices(self) -> tuple[int, ...]:
        """Indices (into :attr:`agents`) of the evaluated egos."""
        return tuple(i for i, a in enumerate(self.agents) if a.role == "ego")

    @property
    def steps_per_frame(self) -> int:
        """Simulation steps per env frame."""
        return round(1.0 / (self.frame_hz * self.sim_dt))

    @property
    def frame_dt(self) -> float:
        """Seconds per env frame."""
        return self.steps_per_frame * self.sim_dt

    @property
    def max_frames(self) -> int:
        """Frames until truncation."""
        return round(self.duration_s / self.frame_dt)


# Short names accepted as overrides, for the fields researchers change most.
_ALIASES: dict[str, str] = {
    "channel": "comm.channel",
    "codec": "comm.codec",
    "policy": "comm.policy",
    "loss": "comm.channel.loss",
    "pipeline": "perception.pipeline",
    "localization": "perception.localization",
}


def _expand_aliases(overrides: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in overrides.items():
        head, sep, rest = key.replace("__", ".").partition(".")
        if head in _ALIASES:
            key = _ALIASES[head] + (sep + rest if sep else "")
        if key == "fusion" and isinstance(value, str):
            key, value = "fusion.method", value
        if key == "backend" and isinstance(value, str):
            key, value = "backend.kind", value
        out[key] = value
    return out


def scenario_path(name: str) -> Path:
    """Path of a built-in scenario file, or ``name`` itself if it is a ``.toml`` path."""
    p = Path(name)
    if p.suffix == ".toml":
        if not p.is_file():
            raise ConfigError(f"scenario file {name!r} does not exist")
        return p
    res = resources.files("refpts_scenarios").joinpath(f"{name}.toml")
    if not res.is_file():
        raise ConfigError(f"unknown scenario {name!r}; built-in scenarios: {', '.join(BUILTIN_SCENARIOS)}")
    return Path(str(res))


def load_scenario(scenario: str | ScenarioConfig | Mapping[str, Any], **overrides: Any) -> ScenarioConfig:
    """Load a scenario by name, TOML path, mapping or config, then apply overrides.

    Args:
        scenario: a built-in name (``"highway"``), a ``.toml`` path, a mapping of the TOML
            content, or a :class:`ScenarioConfig`.
        **overrides: field replacements: ``duration_s=10``, ``fusion="refpts_v"``,
            ``channel={"capacity_bps": 1e6}``, ``comm__channel__loss__model="bernoulli"``.
            Short aliases: ``channel``, ``codec``, ``policy``, ``loss``, ``pipeline``,
            ``localization``; ``backend="highway_env"`` selects the backend.

    Raises:
        ConfigError: unknown scenario, unknown key (named), or invalid value (named).
    """
    if isinstance(scenario, ScenarioConfig):
        cfg = scenario
    elif isinstance(scenario, Mapping):
        cfg = build(ScenarioConfig, scenario, "scenario")
    else:
        with scenario_path(scenario).open("rb") as f:
            try:
                data = tomllib.load(f)
            except tomllib.TOMLDecodeError as e:
                raise ConfigError(f"scenario {scenario!r} is not valid TOML: {e}") from e
        cfg = build(ScenarioConfig, data, "scenario")
    expanded = _expand_aliases(overrides)
    per_agent = {
        k.replace("__", "."): v
        for k, v in expanded.items()
        if k.replace("__", ".").partition(".")[0] in ("agents", "senders") and "." in k.replace("__", ".")
    }
    rest = {k: v for k, v in expanded.items() if k.replace("__", ".") not in per_agent}
    cfg = override(cfg, rest, "scenario")
    return _override_agents(cfg, per_agent) if per_agent else cfg


def _override_agents(cfg: ScenarioConfig, overrides: Mapping[str, Any]) -> ScenarioConfig:
    """Apply ``agents.<name>.<field>`` (one agent) and ``senders.<field>`` (every non-ego agent) overrides.

    So a sweep can put a sender's detector on an axis (``senders.detector=gt,gt_fn20,gt_fn60``: the
    paper's Table 2), turn one agent into an attacker (``agents.sender1.detector=adversarial_shift``)
    or make every sender send-only (``senders.role=send_only``).

    Raises:
        ConfigError: an unknown agent name (the scenario's are listed) or field, or an invalid value.
    """
    names = [a.name for a in cfg.agents]
    per: dict[str, dict[str, Any]] = {}
    for key, value in overrides.items():
        head, _, rest = key.partition(".")
        if head == "senders":
            targets = [a.name for a in cfg.agents if a.role != "ego"]  # send-only senders are senders too
            if not targets:
                raise ConfigError(f"{key}: this scenario has no senders")
        else:
            name, _, rest = rest.partition(".")
            if name not in names or not rest:
                raise ConfigError(f"{key}: unknown agent {name!r}; this scenario's agents: {', '.join(names)}")
            targets = [name]
        for t in targets:
            per.setdefault(t, {})[rest] = value
    agents = tuple(override(a, per[a.name], f"agents.{a.name}") if a.name in per else a for a in cfg.agents)
    return replace(cfg, agents=agents)
