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
        # The innovation's per-component scale ``sqrt(1 - phi^2) * bias_std`` (the product the numpy
        # expression formed first) and the white noise's std, as Python floats for estimate.
        self._innov = (math.sqrt(1.0 - self.phi**2) * self._bias_std).tolist()
        self._white = self._white_std.tolist()

    def estimate(self, true_pose: Pose) -> Pose:
        """Advance the bias one frame and return the pose the agent believes it has."""
        n = self.rng.standard_normal(6).tolist()
        # Innovation scaled so the bias keeps its stationary std: per component, the float64 operations of
        # ``phi * bias + (sqrt(1 - phi^2) * bias_std) * n[:3]`` and ``bias + white_std * n[3:]``, in Python floats.
        phi, (s0, s1, s2), (w0, w1, w2) = self.phi, self._innov, self._white
        b0, b1, b2 = self.bias.tolist()
        b0, b1, b2 = phi * b0 + s0 * n[0], phi * b1 + s1 * n[1], phi * b2 + s2 * n[2]
        self.bias = np.array([b0, b1, b2])
        return Pose(
            true_pose.x + (b0 + w0 * n[3]),
            true_pose.y + (b1 + w1 * n[4]),
            float(wrap_angle(true_pose.yaw + (b2 + w2 * n[5]))),
            true_pose.z,
        )
