"""Rule-based planner on fused tracks: IDM car following, MOBIL lane changes, crossing and junction yielding.

The planner sees only the observation dict (:mod:`refpts_env.observation`): the ego vector
and the padded object table in the agent frame. It never touches ground truth; the oracle is
the same class fed the ground-truth observation (:func:`refpts_agents.oracle`).

Geometry (straight-road approximation, documented because it is an approximation): the
object table is rotated by the ego's ``heading_error`` into a *road frame* whose x runs along
the lane direction and whose origin is the ego's centre. An object's lane, relative to the
ego's lane, is ``round((y + lateral_offset) / lane_width)``; an object *overlaps* relative
lane ``k`` when ``|y + lateral_offset - k * lane_width| < (lane_width + w_y) / 2 + corridor_margin``
where ``w_y`` is the object's extent across the road. Curvature is ignored, which is fine
within the planner's ~100 m look-ahead on highways and at junction approaches.

Longitudinal control is the Intelligent Driver Model (Treiber, Hennecke & Helbing 2000), in
its ACC form (blended with the constant-acceleration heuristic so that it does not brake at
-8 m/s^2 where -3 suffices; ``cah_coolness = 0`` gives plain IDM), evaluated against every
lead at once (vectorized), taking the minimum, plus a kinematic
check: if closing on a lead needs a deceleration ``d = dv^2 / (2 (gap - stop_margin))``
beyond ``idm_b`` the planner brakes at ``d`` (up to the scenario's ``control.accel_min``), so a stopped object that
appears late still gets an emergency stop. Leads are

* tracks ahead overlapping the ego lane (and the target lane while changing lanes);
* *crossing* tracks: constant-velocity predictions that enter the ego-lane corridor within
  ``crossing_horizon`` s, at a time that overlaps (within ``conflict_time_gap``) the ego's own
  passage of the conflict zone, become a stopped virtual lead at the conflict point;
* near a junction (``dist_to_junction < junction_horizon``) such a conflict at or beyond the
  stop line puts the stopped virtual lead *at the stop line* instead (yield, then go when
  clear), unless stopping there would need more than ``junction_commit_decel`` (the ego is
  committed and goes through).

Lane changes follow MOBIL (Kesting, Treiber & Helbing 2007) with politeness ``politeness``,
threshold ``lc_threshold`` and safe deceleration ``b_safe``, plus explicit front/rear gap
checks, a cool-down, no lane changes close to junctions, and only into lanes that exist.

``dist_to_junction`` is read as the distance from the ego's front bumper to the stop line.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from refpts_env.config import ConfigError, build, check_range
from refpts_env.control import ControlConfig
from refpts_env.observation import EGO, EGO_FEATURES, JUNCTION_NONE, OBJ, OBJECT_FEATURES
from refpts_env.policies import PLAN_TIMES, PolicyOutput

from .car_following import acc_accel

if TYPE_CHECKING:
    from refpts_env.scenario import ScenarioConfig


@dataclass(frozen=True)
class PlannerConfig:
    """Rule-based planner parameters (IDM / MOBIL textbook defaults).

    Attributes:
        desired_speed: IDM desired speed v0, m/s (the lane's speed limit caps it).
        idm_a: IDM maximum acceleration a, m/s^2.
        idm_b: IDM comfortable deceleration b, m/s^2 (also the kinematic-check threshold).
        idm_s0: IDM jam distance s0, m.
        idm_headway: IDM time headway T, s.
        idm_delta: IDM acceleration exponent.
        cah_coolness: ACC-model coolness c in [0, 1): blend toward the constant-acceleration
            heuristic where plain IDM overreacts (0 = plain IDM; 0.99 = Treiber & Kesting).
        stop_margin: m kept free in front when the kinematic check computes the needed decel.
        corridor_margin: m added to the lane-overlap half width ((lane_width + w) / 2).
        min_score: tracks with a lower confidence are ignored. The default 0.25 drops one-frame
            clutter tracks (a tentative track reports half its detection score), which otherwise
            cause phantom emergency stops; ground truth has score 1.
        politeness: MOBIL politeness factor p.
        lc_threshold: MOBIL switching threshold, m/s^2.
        b_safe: MOBIL safe deceleration, m/s^2 (new follower and ego in the target lane).
        lc_min_gap: minimum front and rear bumper gaps in the target lane, m.
        lc_cooldown: s between the starts of two lane changes.
        lc_start_delay_s: s after reset before the first lane change: the tracker needs a few frames to
            confirm the cars alongside (at the first frame every track is tentative, and a car a detector
            missed once is not there at all), so an empty-looking neighbour lane is not trusted at once.
        lc_duration: s of the lateral move of a lane change (plan shape; progress tracking).
        lane_keep_time: s over which the plan returns to the lane centre.
        crossing_horizon: s of constant-velocity prediction for crossing tracks.
        crossing_min_lateral_speed: m/s of lateral speed toward the ego lane that makes a crossing track.
        crossing_min_angle_deg: a crossing track's velocity makes at least this angle with the road
            (traffic ahead on a curve drifts sideways at a few degrees; it is not crossing).
        conflict_time_gap: s of clearance required between the ego and a crossing track at the conflict zone.
        junction_horizon: m; yielding at the stop line only when the junction is closer than this.
        junction_commit_decel: m/s^2; if stopping at the line needs more, the ego goes through.
        stop_line_margin: m before the stop line where the ego stops when yielding.
        no_lc_before_junction: m; no lane changes closer than this to a junction.
        fallback_lane_width: m used when the observation reports a non-positive lane width.
        rollout_dt: s, integration step of the planned trajectory.

    The action interface (flavour, acceleration limits, discrete accelerations) and the frame
    period are the scenario's (:class:`~refpts_env.control.ControlConfig`, ``frame_hz``): the
    planner is given them, it keeps no copy.
    """

    desired_speed: float = 30.0
    idm_a: float = 1.0
    idm_b: float = 1.5
    idm_s0: float = 2.0
    idm_headway: float = 1.5
    idm_delta: float = 4.0
    cah_coolness: float = 0.99
    stop_margin: float = 1.0
    corridor_margin: float = 0.0
    min_score: float = 0.25
    politeness: float = 0.5
    lc_threshold: float = 0.2
    b_safe: float = 4.0
    lc_min_gap: float = 2.0
    lc_cooldown: float = 4.0
    lc_start_delay_s: float = 1.0
    lc_duration: float = 3.5
    lane_keep_time: float = 2.0
    crossing_horizon: float = 5.0
    crossing_min_lateral_speed: float = 0.5
    crossing_min_angle_deg: float = 25.0
    conflict_time_gap: float = 1.5
    junction_horizon: float = 50.0
    junction_commit_decel: float = 5.0
    stop_line_margin: float = 1.0
    no_lc_before_junction: float = 30.0
    fallback_lane_width: float = 3.5
    rollout_dt: float = 0.1

    def __post_init__(self) -> None:
        p = "planner."
        check_range(p + "desired_speed", self.desired_speed, 0.5, 70.0)
        check_range(p + "idm_a", self.idm_a, 0.1, 6.0)
        check_range(p + "idm_b", self.idm_b, 0.1, 12.0)
        check_range(p + "idm_s0", self.idm_s0, 0.0, 20.0)
        check_range(p + "idm_headway", self.idm_headway, 0.0, 5.0)
        check_range(p + "idm_delta", self.idm_delta, 1.0, 10.0)
        check_range(p + "cah_coolness", self.cah_coolness, 0.0, 1.0, hi_open=True)
        check_range(p + "stop_margin", self.stop_margin, 0.0, 10.0)
        check_range(p + "corridor_margin", self.corridor_margin, -1.0, 2.0)
        check_range(p + "min_score", self.min_score, 0.0, 1.0)
        check_range(p + "politeness", self.politeness, 0.0, 2.0)
        check_range(p + "lc_threshold", self.lc_threshold, 0.0, 5.0)
        check_range(p + "b_safe", self.b_safe, 0.5, 12.0)
        check_range(p + "lc_min_gap", self.lc_min_gap, 0.0, 50.0)
        check_range(p + "lc_cooldown", self.lc_cooldown, 0.0, 60.0)
        check_range(p + "lc_start_delay_s", self.lc_start_delay_s, 0.0, 60.0)
        check_range(p + "lc_duration", self.lc_duration, 0.5, 10.0)
        check_range(p + "lane_keep_time", self.lane_keep_time, 0.5, 10.0)
        check_range(p + "crossing_horizon", self.crossing_horizon, 0.5, 20.0)
        check_range(p + "crossing_min_lateral_speed", self.crossing_min_lateral_speed, 0.05, 10.0)
        check_range(p + "crossing_min_angle_deg", self.crossing_min_angle_deg, 0.0, 89.0)
        check_range(p + "conflict_time_gap", self.conflict_time_gap, 0.0, 10.0)
        check_range(p + "junction_horizon", self.junction_horizon, 0.0, JUNCTION_NONE)
        check_range(p + "junction_commit_decel", self.junction_commit_decel, 0.5, 12.0)
        check_range(p + "stop_line_margin", self.stop_line_margin, 0.0, 10.0)
        check_range(p + "no_lc_before_junction", self.no_lc_before_junction, 0.0, JUNCTION_NONE)
        check_range(p + "fallback_lane_width", self.fallback_lane_width, 1.0, 10.0)
        check_range(p + "rollout_dt", self.rollout_dt, 0.01, 0.5)
        steps = np.asarray(PLAN_TIMES) / self.rollout_dt
        if not np.allclose(steps, np.round(steps), atol=1e-6):
            raise ConfigError(f"planner.rollout_dt must divide the plan times {PLAN_TIMES}, got {self.rollout_dt}")

    def check_against(self, control: ControlConfig) -> None:
        """Cross-check with the scenario's action limits.

        Raises:
            ConfigError: naming both fields, if the planner asks for more than the vehicle can do.
        """
        for name, want, limit, limit_name in (
            ("idm_a", self.idm_a, control.accel_max, "control.accel_max"),
            ("idm_b", self.idm_b, -control.accel_min, "-control.accel_min"),
            ("b_safe", self.b_safe, -control.accel_min, "-control.accel_min"),
            ("junction_commit_decel", self.junction_commit_decel, -control.accel_min, "-control.accel_min"),
        ):
            if want > limit:
                raise ConfigError(f"planner.{name} ({want:g}) exceeds {limit_name} ({limit:g})")


def _road_frame(rows: np.ndarray, he: float) -> tuple[np.ndarray, ...]:
    """Object-table rows in the road frame: x, y, vx, vy and the half extents along / across the road.

    Agent frame -> road frame is a rotation by +heading_error (agent yaw = lane direction + he).
    """
    c, s = np.cos(he), np.sin(he)
    x = c * rows[:, OBJ["x"]] - s * rows[:, OBJ["y"]]
    y = s * rows[:, OBJ["x"]] + c * rows[:, OBJ["y"]]
    vx = c * rows[:, OBJ["vx"]] - s * rows[:, OBJ["vy"]]
    vy = s * rows[:, OBJ["vx"]] + c * rows[:, OBJ["vy"]]
    yaw = rows[:, OBJ["yaw"]] + he
    hl, hw = 0.5 * np.abs(rows[:, OBJ["length"]]), 0.5 * np.abs(rows[:, OBJ["width"]])
    ex = hl * np.abs(np.cos(yaw)) + hw * np.abs(np.sin(yaw))
    ey = hl * np.abs(np.sin(yaw)) + hw * np.abs(np.cos(yaw))
    return x, y, vx, vy, ex, ey


def _smoothstep(u: np.ndarray) -> np.ndarray:
    """Quintic 0 -> 1 with zero slope and curvature at both ends."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (10.0 - 15.0 * u + 6.0 * u * u)


@dataclass(frozen=True, eq=False)
class _Scene:
    """The observation in the road frame (ego centre origin, x along the lane)."""

    v: float
    v0: float
    lane: int
    num_lanes: int
    lw: float
    off: float
    he: float
    djx: float
    length: float  # own length (the vehicle's, from the observation)
    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    ex: np.ndarray  # half extent along the road
    ey: np.ndarray  # half extent across the road
    unsure: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # x, y, ex, ey of tracks below min_score


class RulePlanner:
    """IDM + MOBIL planner with crossing and junction yielding on the observation dict.

    Call it with one agent's observation; it returns a :class:`PolicyOutput` whose ``action``
    is ``[accel, lane_cmd]`` (or a discrete id in discrete mode) and whose ``plan`` is
    ``(6, 2)`` waypoints in the agent frame at 0.5 ... 3.0 s. Stateful only for lane-change
    progress and cool-down: call :meth:`reset` between episodes.

    Attributes:
        rejected_rows: count of masked-in object rows dropped for non-finite values.
        last_reason: short tag of what limited the last acceleration (``"free"``, ``"lead"``,
            ``"crossing"``, ``"junction"``), for debugging and tests.
    """

    def __init__(
        self,
        cfg: PlannerConfig | None = None,
        control: ControlConfig | None = None,
        frame_dt: float = 0.2,
        observation_source: str = "own",
    ) -> None:
        self.cfg = cfg or PlannerConfig()
        self.control = control or ControlConfig(action="continuous")
        self.cfg.check_against(self.control)
        check_range("frame_dt", frame_dt, 0.01, 2.0)
        self.frame_dt = float(frame_dt)
        if observation_source not in ("own", "ground_truth"):
            raise ConfigError(f"observation_source must be 'own' or 'ground_truth', got {observation_source!r}")
        #: ``"ground_truth"`` makes the runner feed ``env.oracle_observation`` (the oracle).
        self.observation_source = observation_source
        n = int(np.rint(PLAN_TIMES[-1] / self.cfg.rollout_dt))
        self._n_steps = n
        self._plan_idx = np.round(np.asarray(PLAN_TIMES) / self.cfg.rollout_dt).astype(int) - 1
        self._a_lo, self._a_hi = self.control.accel_min, self.control.accel_max
        self.rejected_rows = 0
        self.last_reason = "free"
        self.reset()

    @classmethod
    def for_scenario(cls, scenario: ScenarioConfig, ground_truth: bool = False) -> RulePlanner:
        """The planner a scenario configures: its ``[planner]`` table, its control interface and frame period.

        Args:
            scenario: the scenario.
            ground_truth: build the oracle (the same planner, fed ground truth by the runner).

        Raises:
            ConfigError: on an unknown or invalid ``planner.*`` key (named).
        """
        cfg = build(PlannerConfig, scenario.planner, "planner")
        return cls(cfg, scenario.control, scenario.frame_dt, "ground_truth" if ground_truth else "own")

    def reset(self) -> None:
        """Forget lane-change progress and cool-down."""
        self._lc_target: int | None = None  # absolute target lane index while changing
        self._lc_timer = 0.0
        self._since_lc = self.cfg.lc_cooldown - self.cfg.lc_start_delay_s  # first change after the delay

    # ------------------------------------------------------------------ parsing
    def _scene(self, obs: Mapping[str, np.ndarray]) -> _Scene:
        if not isinstance(obs, Mapping) or not {"ego", "objects", "mask"} <= set(obs):
            raise ValueError("observation must be a mapping with keys 'ego', 'objects', 'mask'")
        ego = np.asarray(obs["ego"], dtype=np.float64)
        objs = np.asarray(obs["objects"], dtype=np.float64)
        mask = np.asarray(obs["mask"])
        if ego.shape != (len(EGO_FEATURES),):
            raise ValueError(f"obs['ego'] must have shape ({len(EGO_FEATURES)},), got {ego.shape}")
        if objs.ndim != 2 or objs.shape[1] != len(OBJECT_FEATURES):
            raise ValueError(f"obs['objects'] must have shape (M, {len(OBJECT_FEATURES)}), got {objs.shape}")
        if mask.shape != (objs.shape[0],):
            raise ValueError(f"obs['mask'] must have shape ({objs.shape[0]},), got {mask.shape}")
        bad = [EGO_FEATURES[i] for i in np.flatnonzero(~np.isfinite(ego))]
        if bad:
            raise ValueError(f"obs['ego'] has non-finite values in {bad}")
        if not ego[EGO["length"]] > 0.0:
            raise ValueError(f"obs['ego'] length must be the vehicle's (positive) length, got {ego[EGO['length']]}")
        rows = objs[mask.astype(bool)]
        finite = np.all(np.isfinite(rows), axis=1)
        self.rejected_rows += int(np.count_nonzero(~finite))
        confident = rows[:, OBJ["score"]] >= self.cfg.min_score
        # Tracks below min_score (new or unconfirmed ones) are no leads, but a lane change must clear them too:
        # a phantom there only costs a lane change, a real car missed there is a side collision.
        unsure = rows[finite & ~confident & (rows[:, OBJ["score"]] > 0.0)]
        rows = rows[finite & confident]

        lw = float(ego[EGO["lane_width"]])
        num_lanes = int(np.rint(ego[EGO["num_lanes"]]))
        if lw <= 0.0:  # off road / unknown lane: keep a sane corridor, forbid lane changes
            lw, num_lanes = self.cfg.fallback_lane_width, 1
        lim = float(ego[EGO["speed_limit"]])
        v0 = self.cfg.desired_speed if lim <= 0.0 else min(self.cfg.desired_speed, lim)
        he = float(ego[EGO["heading_error"]])
        x, y, vx, vy, ex, ey = _road_frame(rows, he)
        ux, uy, _, _, uex, uey = _road_frame(unsure, he)
        return _Scene(
            v=max(float(ego[EGO["speed"]]), 0.0),
            v0=max(v0, 0.5),
            lane=int(np.rint(ego[EGO["lane_index"]])),
            num_lanes=max(num_lanes, 1),
            lw=lw,
            off=float(ego[EGO["lateral_offset"]]),
            he=he,
            djx=float(ego[EGO["dist_to_junction"]]),
            length=float(ego[EGO["length"]]),
            x=x,
            y=y,
            vx=vx,
            vy=vy,
            ex=ex,
            ey=ey,
            unsure=(ux, uy, uex, uey),
        )

    # ------------------------------------------------------------------ helpers
    def _idm(self, v: np.ndarray | float, v0: float, gap: np.ndarray | float, v_lead: np.ndarray | float) -> np.ndarray:
        c = self.cfg
        return acc_accel(v, v0, gap, v_lead, c.idm_a, c.idm_b, c.idm_s0, c.idm_headway, c.idm_delta, c.cah_coolness)

    def _overlaps_lane(self, sc: _Scene, k: int) -> np.ndarray:
        """Rows overlapping relative lane ``k`` (0 = ego lane, +1 = left)."""
        centre = k * sc.lw - sc.off
        return np.abs(sc.y - centre) < 0.5 * sc.lw + sc.ey + self.cfg.corridor_margin

    def _ahead_behind(self, sc: _Scene, k: int) -> tuple[int, int]:
        """Indices of the nearest lead and follower in relative lane ``k`` (-1 if none)."""
        in_k = self._overlaps_lane(sc, k)
        ahead = np.flatnonzero(in_k & (sc.x > 0.0))
        behind = np.flatnonzero(in_k & (sc.x <= 0.0))
        lead = int(ahead[np.argmin(sc.x[ahead])]) if ahead.size else -1
        foll = int(behind[np.argmax(sc.x[behind])]) if behind.size else -1
        return lead, foll

    def _unsure_beside(self, sc: _Scene, k: int) -> bool:
        """A track below min_score lies in relative lane ``k`` within ``lc_min_gap`` of the ego's flanks."""
        x, y, ex, ey = sc.unsure
        if x.size == 0:
            return False
        centre = k * sc.lw - sc.off
        in_k = np.abs(y - centre) < 0.5 * sc.lw + ey + self.cfg.corridor_margin
        near = np.abs(x) < 0.5 * sc.length + ex + self.cfg.lc_min_gap
        return bool(np.any(in_k & near))

    def _front_gap(self, sc: _Scene, idx: np.ndarray | int) -> np.ndarray:
        return sc.x[idx] - sc.ex[idx] - 0.5 * sc.length

    def _travel_time(self, sc: _Scene, d: np.ndarray) -> np.ndarray:
        """Time for the ego to cover ``d`` m accelerating at idm_a from its speed (cruising at v0)."""
        a = self.cfg.idm_a if sc.v < sc.v0 else 0.0
        d = np.maximum(d, 0.0)
        if a == 0.0:
            return d / max(sc.v, 0.1)
        t = (-sc.v + np.sqrt(sc.v * sc.v + 2.0 * a * d)) / a
        # once v0 is reached the ego cruises
        t_acc = (sc.v0 - sc.v) / a
        d_acc = sc.v * t_acc + 0.5 * a * t_acc * t_acc
        return np.where(d <= d_acc, t, t_acc + (d - d_acc) / sc.v0)

    # ------------------------------------------------------------------ leads
    def _leads(self, sc: _Scene, lanes: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Lead positions (rear, road frame, relative to ego centre), velocities and kind codes.

        Kind: 0 real track in a driven lane, 1 crossing conflict point, 2 junction stop line.
        """
        c = self.cfg
        pos: list[np.ndarray] = []
        vel: list[np.ndarray] = []
        kind: list[np.ndarray] = []
        in_path = np.zeros(sc.x.shape, bool)
        for k in lanes:
            in_path |= self._overlaps_lane(sc, k)
        ahead = in_path & (sc.x > 0.0)
        pos.append(sc.x[ahead] - sc.ex[ahead])
        vel.append(sc.vx[ahead])
        kind.append(np.zeros(int(ahead.sum()), np.int8))

        # crossing tracks: constant-velocity entry into the ego-lane corridor
        centre = -sc.off
        half = 0.5 * sc.lw + sc.ey + c.corridor_margin
        dy = sc.y - centre
        toward = -np.sign(dy) * sc.vy
        # A crossing track moves *across* the road; on a curve, traffic ahead drifts sideways in the
        # ego frame at a few degrees, which is following, not crossing.
        across = np.abs(sc.vy) > np.sin(np.radians(c.crossing_min_angle_deg)) * np.hypot(sc.vx, sc.vy)
        cand = ~in_path & (toward > c.crossing_min_lateral_speed) & across
        if np.any(cand):
            vyabs = np.abs(sc.vy[cand])
            t_in = (np.abs(dy[cand]) - half[cand]) / vyabs
            t_out = (np.abs(dy[cand]) + half[cand]) / vyabs
            x_in = sc.x[cand] + sc.vx[cand] * t_in
            x_out = sc.x[cand] + sc.vx[cand] * t_out
            x_lo = np.minimum(x_in, x_out) - sc.ex[cand]
            x_hi = np.maximum(x_in, x_out) + sc.ex[cand]
            front = 0.5 * sc.length
            reach = sc.v * c.crossing_horizon + 50.0
            te_in = self._travel_time(sc, x_lo - front)
            te_out = self._travel_time(sc, x_hi + front)
            conflict = (
                (t_in < c.crossing_horizon)
                & (x_hi > front)
                & (x_lo - front < reach)
                & (t_in < te_out + c.conflict_time_gap)
                & (t_out > te_in - c.conflict_time_gap)
            )
            if np.any(conflict):
                x_conf = np.maximum(x_lo[conflict], front)
                near_jx = sc.djx < min(c.junction_horizon, JUNCTION_NONE - 1.0)
                stop_gap = max(sc.djx - c.stop_line_margin, 0.1)
                committed = sc.v * sc.v / (2.0 * stop_gap) > c.junction_commit_decel
                at_jx = near_jx and not committed and bool(np.any(x_conf - front >= sc.djx - 1.0))
                if at_jx:
                    # a virtual stopped object whose rear is s0 - margin past the line: IDM halts at the margin
                    pos.append(np.array([front + sc.djx + c.idm_s0 - c.stop_line_margin]))
                    vel.append(np.zeros(1))
                    kind.append(np.full(1, 2, np.int8))
                else:
                    pos.append(x_conf)
                    vel.append(np.zeros(x_conf.shape))
                    kind.append(np.ones(x_conf.shape, np.int8))
        return np.concatenate(pos), np.concatenate(vel), np.concatenate(kind)

    def _accel(self, v: float, v0: float, gaps: np.ndarray, v_lead: np.ndarray) -> tuple[float, int]:
        """Min over leads of IDM and the kinematic required-decel check; returns (accel, limiting lead or -1)."""
        c = self.cfg
        a_free = float(self._idm(v, v0, np.inf, 0.0))
        if gaps.size == 0:
            return float(np.clip(a_free, self._a_lo, self._a_hi)), -1
        a = self._idm(v, v0, gaps, v_lead)
        closing = np.maximum(v - v_lead, 0.0)
        d_req = closing * closing / (2.0 * np.maximum(gaps - c.stop_margin, 0.1))
        a = np.where(d_req > c.idm_b, np.minimum(a, -d_req), a)
        i = int(np.argmin(a))
        best = min(a_free, float(a[i]))
        return float(np.clip(best, self._a_lo, self._a_hi)), (i if a[i] < a_free else -1)

    # ------------------------------------------------------------------ MOBIL
    def _mobil(self, sc: _Scene) -> int:
        """+1 / -1 to start a lane change left / right, 0 to stay."""
        c = self.cfg
        if self._lc_target is not None or self._since_lc < c.lc_cooldown:
            return 0
        if sc.djx < c.no_lc_before_junction:
            return 0
        lead0, foll0 = self._ahead_behind(sc, 0)
        gap_l0 = self._front_gap(sc, lead0) if lead0 >= 0 else np.inf
        v_l0 = sc.vx[lead0] if lead0 >= 0 else 0.0
        a_c = float(self._idm(sc.v, sc.v0, gap_l0, v_l0))
        if foll0 >= 0:
            v_o = max(float(sc.vx[foll0]), 0.0)
            v0_o = max(sc.v0, v_o)
            rear0 = -sc.x[foll0] - sc.ex[foll0] - 0.5 * sc.length
            a_o = float(self._idm(v_o, v0_o, rear0, sc.v))
            gap_o_l0 = (sc.x[lead0] - sc.ex[lead0]) - (sc.x[foll0] + sc.ex[foll0]) if lead0 >= 0 else np.inf
            a_o_new = float(self._idm(v_o, v0_o, gap_o_l0, v_l0))
        else:
            a_o = a_o_new = 0.0
        best, best_gain = 0, c.lc_threshold
        for k in (1, -1):
            if not 0 <= sc.lane + k < sc.num_lanes:
                continue
            if self._unsure_beside(sc, k):
                continue
            lead, foll = self._ahead_behind(sc, k)
            gap_l = float(self._front_gap(sc, lead)) if lead >= 0 else np.inf
            v_l = float(sc.vx[lead]) if lead >= 0 else 0.0
            if gap_l < c.lc_min_gap:
                continue
            a_c_new = float(self._idm(sc.v, sc.v0, gap_l, v_l))
            if a_c_new < -c.b_safe:
                continue
            if foll >= 0:
                rear = float(-sc.x[foll] - sc.ex[foll] - 0.5 * sc.length)
                if rear < c.lc_min_gap:
                    continue
                v_n = max(float(sc.vx[foll]), 0.0)
                v0_n = max(sc.v0, v_n)
                a_n_new = float(self._idm(v_n, v0_n, rear, sc.v))
                if a_n_new < -c.b_safe:
                    continue
                gap_n_l = (sc.x[lead] - sc.ex[lead]) - (sc.x[foll] + sc.ex[foll]) if lead >= 0 else np.inf
                a_n = float(self._idm(v_n, v0_n, gap_n_l, v_l))
            else:
                a_n = a_n_new = 0.0
            gain = a_c_new - a_c + c.politeness * ((a_n_new - a_n) + (a_o_new - a_o))
            if gain > best_gain:
                best, best_gain = k, gain
        return best

    # ------------------------------------------------------------------ main
    def __call__(self, obs: Mapping[str, np.ndarray]) -> PolicyOutput:
        """Plan one frame: returns the action and the (6, 2) plan in the agent frame."""
        c = self.cfg
        sc = self._scene(obs)
        self._since_lc += self.frame_dt
        if self._lc_target is not None:
            self._lc_timer += self.frame_dt
            settled = sc.lane == self._lc_target and abs(sc.off) < 0.25 * sc.lw
            if settled or self._lc_timer > c.lc_duration + 1.0 or not 0 <= self._lc_target < sc.num_lanes:
                self._lc_target = None
        lane_cmd = self._mobil(sc)
        if lane_cmd != 0:
            self._lc_target = sc.lane + lane_cmd
            self._lc_timer = 0.0
            self._since_lc = 0.0
        lanes = (0,) if self._lc_target is None else (0, self._lc_target - sc.lane)
        lead_pos, lead_vel, lead_kind = self._leads(sc, tuple(dict.fromkeys(lanes)))

        # longitudinal rollout against constant-velocity leads; step 0 is the action
        front = 0.5 * sc.length
        dt = c.rollout_dt
        v, x = sc.v, 0.0
        xs = np.empty(self._n_steps)
        accel0, reason = 0.0, -1
        for n in range(self._n_steps):
            gaps = lead_pos + lead_vel * (n * dt) - x - front
            a, lim = self._accel(v, sc.v0, gaps, lead_vel)
            if n == 0:
                accel0, reason = a, lim
            v_next = v + a * dt
            if v_next < 0.0:  # stops within the step: no reversing
                x += v * v / (2.0 * -a) if a < 0.0 else 0.0
                v = 0.0
            else:
                x += 0.5 * (v + v_next) * dt
                v = v_next
            xs[n] = x
        self.last_reason = "free" if reason < 0 else ("lead", "crossing", "junction")[int(lead_kind[reason])]

        # lateral: finish the lane change (or return to the lane centre) with a quintic profile
        t = np.asarray(PLAN_TIMES)
        if self._lc_target is not None:
            y_goal = (self._lc_target - sc.lane) * sc.lw - sc.off
            dur = max(c.lc_duration - self._lc_timer, 1.0)
        else:
            y_goal, dur = -sc.off, c.lane_keep_time
        road = np.stack([xs[self._plan_idx], y_goal * _smoothstep(t / dur)], axis=1)
        cs, sn = np.cos(sc.he), np.sin(sc.he)
        plan = np.stack([cs * road[:, 0] + sn * road[:, 1], -sn * road[:, 0] + cs * road[:, 1]], axis=1)

        return PolicyOutput(action=self.control.make_action(accel0, lane_cmd), plan=plan.astype(np.float64))
