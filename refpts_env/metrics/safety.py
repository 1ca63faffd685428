"""Closed-loop safety metrics: collisions that happened, who with and whether the ego could see them, TTC, braking.

:class:`SafetyRecorder` takes one record per frame for one ego agent:

* ``t``: simulation time, s (strictly increasing);
* ``odometer``: m driven since reset (``AgentStates.odometer``);
* ``accel``: the ego's longitudinal acceleration this frame, m/s^2 (true, e.g. from speeds);
* ``collided_with``: ids of the objects the ego collided with during the frame (from
  ``WorldState.collisions`` via :func:`collision_partners`), empty when none;
* ``seen_own``: ground-truth ids the ego's OWN detector saw this frame;
* ``seen_v2v``: ground-truth ids present in the ego's picture only through V2V;
* ``ttc``: time to collision with the lead in the ego's path (:func:`lead_ttc_from_world`), s;
* ``route_done``: the route's end was reached.

A collision *event* is the first frame of contact with a given other party; contact with
the same party in the following frames continues that event. Its visibility is judged in
the frame of that first contact: ``"own_sensor"`` if the party's id is in ``seen_own``, else
``"v2v_only"`` if in ``seen_v2v``, else ``"unseen"``. A hard-braking event is the onset of a
run of frames with ``accel < hard_brake_accel`` (a run counts once, whatever its length, so
the count does not depend on the frame rate).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from refpts_env.config import check_range
from refpts_env.kernels import metrics_kernels
from refpts_env.types import WorldState

VISIBILITY: tuple[str, ...] = ("own_sensor", "v2v_only", "unseen")


def collisions_per_100km(collisions: float, distance_m: float) -> float:
    """Collision rate per 100 km driven (NaN when nothing was driven).

    Raises:
        ValueError: on a negative count or distance.
    """
    if collisions < 0 or distance_m < 0 or not np.isfinite(distance_m):
        raise ValueError(f"collisions and distance must be non-negative and finite, got {collisions}, {distance_m}")
    if distance_m == 0:
        return float("nan")
    return float(collisions) / (distance_m / 100_000.0)


def collision_partners(pairs: np.ndarray, ego_id: int) -> np.ndarray:
    """Ids that collided with ``ego_id`` from ``WorldState.collisions`` (K, 2) pairs, sorted, unique."""
    p = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if p.shape[0] == 0:  # the usual frame: no collision at all
        return np.zeros(0, np.int64)
    other = np.concatenate([p[p[:, 0] == ego_id, 1], p[p[:, 1] == ego_id, 0]])
    return np.unique(other[other != ego_id])


def time_to_collision(
    ego_xy: np.ndarray,
    ego_vel: np.ndarray,
    ego_len: float,
    ego_wid: float,
    ego_yaw: float,
    others_xy: np.ndarray,
    others_vel: np.ndarray,
    others_len: np.ndarray,
    others_wid: np.ndarray,
    others_yaw: np.ndarray | None = None,
    corridor_margin: float = 0.0,
) -> tuple[float, int]:
    """TTC to the leading object in the ego's path, all inputs in the world frame.

    The others are moved into the ego frame (x forward). An object is *in the path* when
    ``x > 0`` and ``|y| < (ego_wid + w_y) / 2 + corridor_margin``, with ``w_y`` its extent
    across the ego heading; the *lead* is the in-path object with the smallest bumper gap
    ``x - (ego_len + l_x) / 2`` (``l_x`` its extent along the heading). TTC is
    ``gap / closing speed`` with closing = ego forward speed - lead forward speed; it is
    ``inf`` when there is no lead or the lead is not closing, and 0 when the gap is <= 0.

    Args:
        ego_xy: (2,) ego centre. ego_vel: (2,) ego velocity. ego_len, ego_wid: m. ego_yaw: rad.
        others_xy: (N, 2). others_vel: (N, 2). others_len, others_wid: (N,). others_yaw: (N,)
            headings (None: aligned with the ego).
        corridor_margin: m added to the half-width of the path corridor.

    Returns:
        ``(ttc, index of the lead in the inputs or -1)``.
    """
    oxy = np.asarray(others_xy, np.float64).reshape(-1, 2)
    n = oxy.shape[0]
    ovel = np.asarray(others_vel, np.float64).reshape(n, 2)
    olen = np.asarray(others_len, np.float64).reshape(n)
    owid = np.asarray(others_wid, np.float64).reshape(n)
    if n == 0:
        return float("inf"), -1
    c, s = np.cos(ego_yaw), np.sin(ego_yaw)
    d = oxy - np.asarray(ego_xy, np.float64).reshape(2)
    x = c * d[:, 0] + s * d[:, 1]
    y = -s * d[:, 0] + c * d[:, 1]
    rel_yaw = np.zeros(n) if others_yaw is None else np.asarray(others_yaw, np.float64).reshape(n) - ego_yaw
    lx = olen * np.abs(np.cos(rel_yaw)) + owid * np.abs(np.sin(rel_yaw))
    wy = olen * np.abs(np.sin(rel_yaw)) + owid * np.abs(np.cos(rel_yaw))
    in_path = (x > 0.0) & (np.abs(y) < 0.5 * (ego_wid + wy) + corridor_margin)
    if not np.any(in_path):
        return float("inf"), -1
    gap = np.where(in_path, x - 0.5 * (ego_len + lx), np.inf)
    i = int(np.argmin(gap))
    ev = np.asarray(ego_vel, np.float64).reshape(2)
    closing = (c * ev[0] + s * ev[1]) - (c * ovel[i, 0] + s * ovel[i, 1])
    if gap[i] <= 0.0:
        return 0.0, i
    if closing <= 0.0:
        return float("inf"), i
    return float(gap[i] / closing), i


def lead_ttc_from_world(world: WorldState, agent: int, corridor_margin: float = 0.0) -> float:
    """:func:`time_to_collision` of possible agent ``agent`` against every other object, from ground truth."""
    r = int(world.agent_rows[agent])
    if r < 0:
        raise KeyError(f"agent {agent} is not present")
    # time_to_collision(ego row, every other row), computed over all rows with the ego's row left out
    # of the path instead of copying the other rows out: the same elementwise operations on the same
    # values, so the same lead and the same TTC, bit for bit (tests/test_metrics_safety.py).
    pos = np.asarray(world.pos, np.float64)
    vel = np.asarray(world.vel, np.float64)
    size = np.asarray(world.size, np.float64)
    if pos.shape[0] <= 1:
        return float("inf")
    ego_yaw = float(world.yaw[r])
    ego_len, ego_wid = float(size[r, 0]), float(size[r, 1])
    c, s = np.cos(ego_yaw), np.sin(ego_yaw)
    kernels = metrics_kernels()
    if kernels is not None and pos.ndim == vel.ndim == size.ndim == 2:
        # The steps below in one compiled pass over the rows (the cosines and sines from numpy).
        rel_yaw = np.asarray(world.yaw, np.float64) - ego_yaw
        cr, sr = np.abs(np.cos(rel_yaw)), np.abs(np.sin(rel_yaw))
        return float(kernels.lead_ttc(pos, vel, size, cr, sr, r, float(c), float(s), float(corridor_margin)))
    d = pos[:, :2] - pos[r, :2]
    x = c * d[:, 0] + s * d[:, 1]
    y = -s * d[:, 0] + c * d[:, 1]
    rel_yaw = np.asarray(world.yaw, np.float64) - ego_yaw
    cr, sr = np.abs(np.cos(rel_yaw)), np.abs(np.sin(rel_yaw))
    olen, owid = size[:, 0], size[:, 1]
    lx = olen * cr + owid * sr
    wy = olen * sr + owid * cr
    in_path = (x > 0.0) & (np.abs(y) < 0.5 * (ego_wid + wy) + corridor_margin)
    in_path[r] = False
    if not in_path.any():
        return float("inf")
    gap = np.where(in_path, x - 0.5 * (ego_len + lx), np.inf)
    i = int(gap.argmin())
    ev = vel[r]
    closing = (c * ev[0] + s * ev[1]) - (c * vel[i, 0] + s * vel[i, 1])
    if gap[i] <= 0.0:
        return 0.0
    if closing <= 0.0:
        return float("inf")
    return float(gap[i] / closing)


def _isfinite(x: object) -> bool:
    """``np.isfinite(x)``; for a Python float (the env's inputs) math's test, the same answer for less."""
    return math.isfinite(x) if type(x) is float else np.isfinite(x)  # type: ignore[call-overload,return-value]


@dataclass(frozen=True)
class SafetyConfig:
    """Safety-metric settings.

    Attributes:
        hard_brake_accel: an acceleration below this (m/s^2, negative) is hard braking.
        odometer_start: odometer reading at the start of the evaluated span, m.
    """

    hard_brake_accel: float = -4.0
    odometer_start: float = 0.0

    def __post_init__(self) -> None:
        check_range("safety.hard_brake_accel", self.hard_brake_accel, -20.0, 0.0, hi_open=True)
        check_range("safety.odometer_start", self.odometer_start, 0.0, 1e9)


@dataclass(frozen=True)
class CollisionEvent:
    """One closed-loop collision: when, with whom, and whether the ego could see the other party."""

    t: float
    other_id: int
    visibility: str


class SafetyRecorder:
    """Per-episode closed-loop safety metrics of one ego (inputs: see the module docstring)."""

    def __init__(self, cfg: SafetyConfig | None = None) -> None:
        self.cfg = cfg or SafetyConfig()
        self.events: list[CollisionEvent] = []
        self._prev_contacts: set[int] = set()
        self._t_last = -np.inf
        self._odo = self.cfg.odometer_start
        self._min_ttc = np.inf
        self._hard = 0
        self._braking = False
        self._frames = 0
        self._route_done = False

    def add_frame(
        self,
        t: float,
        odometer: float,
        accel: float,
        collided_with: np.ndarray | list[int] | tuple[int, ...] = (),
        seen_own: np.ndarray | list[int] | set[int] | tuple[int, ...] = (),
        seen_v2v: np.ndarray | list[int] | set[int] | tuple[int, ...] = (),
        ttc: float = float("inf"),
        route_done: bool = False,
    ) -> None:
        """Record one frame.

        Raises:
            ValueError: on a non-increasing time, a non-finite odometer or accel, or a negative TTC.
        """
        if not _isfinite(t) or t <= self._t_last:
            raise ValueError(f"frame time must be finite and increasing, got {t} after {self._t_last}")
        if not _isfinite(odometer) or not _isfinite(accel):
            raise ValueError(f"odometer and accel must be finite, got {odometer}, {accel}")
        if (math.isnan(ttc) if type(ttc) is float else np.isnan(ttc)) or ttc < 0:
            raise ValueError(f"ttc must be >= 0 (inf when none), got {ttc}")
        self._t_last = float(t)
        self._frames += 1
        self._odo = max(self._odo, float(odometer))
        self._min_ttc = min(self._min_ttc, float(ttc))
        hard = accel < self.cfg.hard_brake_accel
        if hard and not self._braking:
            self._hard += 1
        self._braking = bool(hard)
        if isinstance(collided_with, np.ndarray) and collided_with.size == 0:
            contacts: set[int] = set()  # the usual frame
        else:
            contacts = {int(i) for i in np.asarray(collided_with, np.int64).reshape(-1)}
        if contacts - self._prev_contacts:
            own = {int(i) for i in np.asarray(list(seen_own), np.int64).reshape(-1)}
            v2v = {int(i) for i in np.asarray(list(seen_v2v), np.int64).reshape(-1)}
            for other in sorted(contacts - self._prev_contacts):
                vis = "own_sensor" if other in own else ("v2v_only" if other in v2v else "unseen")
                self.events.append(CollisionEvent(float(t), other, vis))
        self._prev_contacts = contacts
        self._route_done |= bool(route_done)

    def summary(self) -> dict[str, float]:
        """Episode metrics.

        Returns:
            ``collisions`` (events), ``collisions_per_100km``, ``collisions_own_sensor`` /
            ``collisions_v2v_only`` / ``collisions_unseen``, ``first_collision_time`` (s, NaN if
            none), ``first_collision_other`` (id, -1 if none), ``first_collision_visibility``
            (index into :data:`VISIBILITY`, NaN if none), ``min_ttc`` (s, inf if never a closing
            lead), ``hard_brakes``, ``hard_brakes_per_km``, ``progress_m``, ``route_done`` (1 if the
            end of the route was reached, else 0), ``frames``.
        """
        dist = self._odo - self.cfg.odometer_start
        n = len(self.events)
        first = self.events[0] if self.events else None
        out = {
            "collisions": float(n),
            "collisions_per_100km": collisions_per_100km(n, dist),
            **{f"collisions_{v}": float(sum(e.visibility == v for e in self.events)) for v in VISIBILITY},
            "first_collision_time": first.t if first else float("nan"),
            "first_collision_other": float(first.other_id) if first else -1.0,
            "first_collision_visibility": float(VISIBILITY.index(first.visibility)) if first else float("nan"),
            "min_ttc": float(self._min_ttc),
            "hard_brakes": float(self._hard),
            "hard_brakes_per_km": self._hard / (dist / 1000.0) if dist > 0 else float("nan"),
            "progress_m": float(dist),
            "route_done": float(self._route_done),
            "frames": float(self._frames),
        }
        return out
