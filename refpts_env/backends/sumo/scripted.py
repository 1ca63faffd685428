"""Scripted (non-connected) vehicles: per-episode jitter, lane-change triggers, the ``ignore_target`` hold.

See :class:`~refpts_env.backends.sumo.config.ScriptedVehicle` for the behaviour each field asks for.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from refpts_env.backends.sumo.config import ScriptedVehicle
from refpts_env.backends.sumo.connection import LC_MODE_SCRIPTED, POS3D, SPEED_MODE_RAW, SPEED_MODE_SUMO
from refpts_env.rng import SeedStreams


class ScriptedDrivers:
    """Drives the scripted vehicles of one backend, one episode at a time.

    Args:
        scripted: the configured vehicles.
        sids: their SUMO ids, in the same order.
        near_sids: per vehicle, the SUMO id its distance trigger watches ("" = none).

    Attributes (per episode, one entry per scripted vehicle):
        done: its lane change has been requested.
        raw: ``ignore_target`` holds its speed with SUMO's safe-speed checks off right now.
        released: ``ignore_target`` is over (lane change done): SUMO drives it.
        lc_gap: bumper-gap threshold of its distance trigger, after jitter (0: no distance trigger).
    """

    def __init__(self, scripted: tuple[ScriptedVehicle, ...], sids: tuple[str, ...], near_sids: tuple[str, ...]):
        self.scripted = scripted
        self.sids = sids
        self.near_sids = near_sids
        self.new_episode()

    def new_episode(self) -> None:
        """Forget the last episode: no lane change requested, nominal trigger gaps."""
        n = len(self.scripted)
        self.done = np.zeros(n, bool)
        self.raw = np.zeros(n, bool)
        self.released = np.zeros(n, bool)
        self.lc_gap = np.array([s.lane_change_gap_m for s in self.scripted], dtype=np.float64)

    def draw_jitter(self, seed: int) -> np.ndarray:
        """Per-episode jitter (seeded stream ``"scripted"``): sets ``lc_gap``, returns the position shifts, metres.

        Nothing is drawn without scripted vehicles.
        """
        sc = self.scripted
        if not sc:
            return np.zeros(0)
        rng = SeedStreams(seed).generator("scripted")
        u = rng.uniform(-1.0, 1.0, size=(len(sc), 2))
        pos_j = np.array([s.position_jitter_m for s in sc]) * u[:, 0]
        gap_j = np.array([s.lane_change_gap_jitter_m for s in sc]) * u[:, 1]
        self.lc_gap = np.maximum(np.array([s.lane_change_gap_m for s in sc]) + gap_j, 0.5)
        self.lc_gap[[not s.lane_change_near for s in sc]] = 0.0
        return pos_j

    def configure(self, veh: Any) -> None:
        """Set lane-change mode, speed and lateral speed of the just inserted vehicles (``veh``: SUMO's vehicle API)."""
        for s, sid in zip(self.scripted, self.sids, strict=True):
            veh.setLaneChangeMode(sid, LC_MODE_SCRIPTED)
            if s.stop:
                veh.setSpeedMode(sid, SPEED_MODE_RAW)
                veh.setSpeed(sid, 0.0)
            else:
                veh.setSpeed(sid, s.speed)
            if s.lane_change_speed_lat > 0.0:
                veh.setMaxSpeedLat(sid, s.lane_change_speed_lat)

    def run(self, veh: Any, t: float, ids: dict[str, int], lengths: np.ndarray, gone: set[str]) -> None:
        """One simulation step of scripted behaviour at episode time ``t``.

        Args:
            veh: SUMO's vehicle API.
            t: seconds since the agents were placed.
            ids: SUMO id -> integer id of every vehicle that has departed.
            lengths: vehicle length by integer id, metres.
            gone: SUMO ids removed by the backend.
        """
        for j, s in enumerate(self.scripted):
            sid = self.sids[j]
            if s.ignore_target and not self.released[j] and sid in ids and sid not in gone:
                self._hold_past_target(veh, j, s, sid)
            if self.done[j] or s.target_lane < 0:
                continue
            fire = 0.0 <= s.lane_change_at_s <= t
            if not fire and s.lane_change_near:
                me, other = veh.getSubscriptionResults(sid), veh.getSubscriptionResults(self.near_sids[j])
                if me and other:
                    d = math.dist(me[POS3D][:2], other[POS3D][:2])
                    other_len = lengths[ids[self.near_sids[j]]]
                    fire = d - other_len <= self.lc_gap[j]
            if fire:
                veh.changeLane(sid, s.target_lane, 1e5)
                self.done[j] = True

    def _hold_past_target(self, veh: Any, j: int, s: ScriptedVehicle, sid: str) -> None:
        """``ignore_target``: no braking for the target while it leads; SUMO drives once the lane change is done."""
        if self.done[j] and veh.getLaneIndex(sid) == s.target_lane and abs(veh.getLateralLanePosition(sid)) < 0.3:
            raw = False
            self.released[j] = True
        elif self.done[j]:
            raw = True  # mid-swerve: SUMO would brake for the target on the shadow lane
        else:
            leader = veh.getLeader(sid, 300.0)
            raw = bool(leader) and leader[0] == self.near_sids[j]
        if raw != self.raw[j]:
            veh.setSpeedMode(sid, SPEED_MODE_RAW if raw else SPEED_MODE_SUMO)
            self.raw[j] = raw
        if raw:
            veh.setSpeed(sid, s.speed)
