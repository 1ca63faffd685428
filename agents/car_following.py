"""Car-following models of the rule planner: the Intelligent Driver Model and its ACC form (vectorized)."""

from __future__ import annotations

import numpy as np

_EPS_GAP = 0.01  # m, floor of a gap in the IDM interaction term (a touching lead -> max braking)


def idm_accel(
    v: np.ndarray | float,
    v0: float,
    gap: np.ndarray | float,
    v_lead: np.ndarray | float,
    a: float,
    b: float,
    s0: float,
    T: float,
    delta: float,
) -> np.ndarray:
    """Intelligent Driver Model acceleration (vectorized over any broadcastable inputs).

    ``a [1 - (v/v0)^delta - (s*/s)^2]``, ``s* = s0 + max(0, v T + v (v - v_lead) / (2 sqrt(a b)))``;
    an infinite ``gap`` gives the free-road term only; gaps are floored at 1 cm.
    """
    v = np.asarray(v, dtype=np.float64)
    gap = np.asarray(gap, dtype=np.float64)
    free = 1.0 - (np.maximum(v, 0.0) / max(v0, 1e-3)) ** delta
    s_star = s0 + np.maximum(0.0, v * T + v * (v - v_lead) / (2.0 * np.sqrt(a * b)))
    finite = np.isfinite(gap)
    inter = np.where(finite, (s_star / np.maximum(np.where(finite, gap, 1.0), _EPS_GAP)) ** 2, 0.0)
    return a * (free - inter)


def acc_accel(
    v: np.ndarray | float,
    v0: float,
    gap: np.ndarray | float,
    v_lead: np.ndarray | float,
    a: float,
    b: float,
    s0: float,
    T: float,
    delta: float,
    coolness: float = 0.99,
) -> np.ndarray:
    """IDM blended with the constant-acceleration heuristic (Treiber & Kesting's ACC model).

    Plain IDM overreacts (far beyond ``b``) when the gap is well below its desired gap while
    the kinematics only need mild braking; the ACC model blends toward the CAH acceleration
    ``a_cah = -max(v - v_lead, 0)^2 / (2 gap)`` (lead acceleration taken as 0) in that case:
    ``a = (1-c) a_idm + c (a_cah + b tanh((a_idm - a_cah) / b))`` where ``a_idm < a_cah``.
    ``coolness = 0`` is plain IDM. Vectorized like :func:`idm_accel`.
    """
    a_idm = idm_accel(v, v0, gap, v_lead, a, b, s0, T, delta)
    gap = np.asarray(gap, dtype=np.float64)
    finite = np.isfinite(gap)
    closing = np.maximum(np.asarray(v, dtype=np.float64) - v_lead, 0.0)
    a_cah = np.where(finite, -closing * closing / (2.0 * np.maximum(np.where(finite, gap, 1.0), _EPS_GAP)), 0.0)
    blend = (1.0 - coolness) * a_idm + coolness * (a_cah + b * np.tanh((a_idm - a_cah) / b))
    return np.where(a_idm >= a_cah, a_idm, blend)


__all__ = ["acc_accel", "idm_accel"]
