"""An agent's belief of its own pose: truth + slowly varying bias + white noise."""

from __future__ import annotations

import math

import numpy as np

from refpts_env.geometry import wrap_angle
from refpts_env.perception.config import LocalizationConfig
from refpts_env.types import Pose


def localize(true_pose: Pose, cfg: LocalizationConfig, rng: np.random.Generator) -> Pose:
    """The pose as the agent believes it: i.i.d. Gaussian white noise per frame, no bias.

    Args:
        true_pose: ground-truth pose.
        cfg: noise levels (``bias_*`` are ignored here: use :class:`Localizer`).
        rng: the agent's pose-noise stream.
    """
    n = rng.standard_normal(3)
    return Pose(
        true_pose.x + cfg.pos_std_m * n[0],
        true_pose.y + cfg.pos_std_m * n[1],
        float(wrap_angle(true_pose.yaw + math.radians(cfg.yaw_std_deg) * n[2])),
        true_pose.z,
    )


class Localizer:
    """Pose noise with an AR(1) (first-order Gauss-Markov) bias, one instance per agent.

    Args:
        cfg: noise levels.
        rng: the agent's pose-noise stream (kept; every :meth:`estimate` draws from it).
            The initial bias is drawn from its stationary law.
        dt_s: time between calls of :meth:`estimate` (one frame; 0.2 s at the default 5 Hz).
    """

    def __init__(self, cfg: LocalizationConfig, rng: np.random.Generator, dt_s: float = 0.2) -> None:
        if isinstance(dt_s, bool) or not (isinstance(dt_s, (int, float)) and math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s must be a positive number of seconds, got {dt_s!r}")
        self.cfg = cfg
        self.rng = rng
        self.phi = math.exp(-dt_s / cfg.bias_tau_s)
        self._bias_std = np.array([cfg.bias_pos_std_m, cfg.bias_pos_std_m, math.radians(cfg.bias_yaw_std_deg)])
        self._white_std = np.array([cfg.pos_std_m, cfg.pos_std_m, math.radians(cfg.yaw_std_deg)])
        self.bias = self._bias_std * rng.standard_normal(3)

    def estimate(self, true_pose: Pose) -> Pose:
        """Advance the bias one frame and return the pose the agent believes it has."""
        n = self.rng.standard_normal(6)
        # Innovation scaled so the bias keeps its stationary std.
        self.bias = self.phi * self.bias + math.sqrt(1.0 - self.phi**2) * self._bias_std * n[:3]
        e = self.bias + self._white_std * n[3:]
        return Pose(
            true_pose.x + float(e[0]), true_pose.y + float(e[1]), float(wrap_angle(true_pose.yaw + e[2])), true_pose.z
        )
