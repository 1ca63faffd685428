"""Packet-loss models for the V2V channel: none, i.i.d. Bernoulli, Gilbert-Elliott bursts, distance-dependent PDR.

A loss model decides, for one broadcast packet from ``src``, which of the candidate
receivers lose it. Models are selected by name through :class:`LossConfig` and the
:data:`LOSS_MODELS` registry; all randomness comes from the generator passed in.

Sources of the defaults (stated, not fitted here):

* Gilbert-Elliott: a two-state Markov chain per *link*, stepped once per packet on
  that link, as fitted to 802.11p V2V measurements by T. Blazek and
  C. F. Mecklenbräuker, "Measurement-Based Burst-Error Performance Modeling for
  Cooperative Intelligent Transport Systems", IEEE T-ITS 20(1), 2019. Their fitted
  tables are not reproduced; the defaults are in their spirit: rare entries into a
  bad state (``p_gb = 0.03``), a mean bad-state sojourn of ``1 / p_bg`` = 3.3
  packets, ~9 % mean loss.
* Distance: logistic packet delivery ratio ``PDR(d) = 1 / (1 + exp((d - d50) / w))``.
  The default (``d50 = 125 m``, ``w = 30 m``) crosses 90 % at 59 m, matching
  published 802.11p urban-junction measurements (PDR >= 90 % only within about
  45-70 m; see DESIGN.md "Channel facts"). For highway line-of-sight use a longer
  curve, e.g. ``d50 = 400 m``, ``w = 60 m``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

from refpts_env.config import check_choice, check_range

LossModelName = Literal["none", "bernoulli", "gilbert_elliott", "distance"]


@dataclass(frozen=True)
class LossConfig:
    """Which loss model a scenario uses, with every model's parameters.

    Attributes:
        model: "none", "bernoulli", "gilbert_elliott" or "distance".
        p_loss: Bernoulli loss probability per packet per receiver, in [0, 1].
        p_gb: Gilbert-Elliott probability of moving good -> bad per packet, in [0, 1].
        p_bg: probability of moving bad -> good per packet, in (0, 1] (mean bad sojourn ``1 / p_bg``).
        loss_good: loss probability in the good state, in [0, 1].
        loss_bad: loss probability in the bad state, in [0, 1].
        d50_m: distance model: distance at which PDR = 0.5, metres, > 0.
        width_m: distance model: logistic width, metres, > 0 (PDR falls 0.73 -> 0.27 over 2 w).
        bursty: distance model only: also apply Gilbert-Elliott bursts on top of the
            distance curve (a packet survives only if both keep it, so the mean PDR is
            ``PDR(d) * (1 - GE loss rate)``).
    """

    model: LossModelName = "none"
    p_loss: float = 0.1
    p_gb: float = 0.03
    p_bg: float = 0.3
    loss_good: float = 0.01
    loss_bad: float = 0.9
    d50_m: float = 125.0
    width_m: float = 30.0
    bursty: bool = False

    def __post_init__(self) -> None:
        check_choice("LossConfig.model", self.model, LOSS_MODELS)
        check_range("LossConfig.p_loss", self.p_loss, 0.0, 1.0)
        check_range("LossConfig.p_gb", self.p_gb, 0.0, 1.0)
        check_range("LossConfig.p_bg", self.p_bg, 0.0, 1.0, lo_open=True)
        check_range("LossConfig.loss_good", self.loss_good, 0.0, 1.0)
        check_range("LossConfig.loss_bad", self.loss_bad, 0.0, 1.0)
        check_range("LossConfig.d50_m", self.d50_m, 0.0, lo_open=True)
        check_range("LossConfig.width_m", self.width_m, 0.0, lo_open=True)


def logistic_pdr(d: np.ndarray | float, d50: float, width: float) -> np.ndarray:
    """Packet delivery ratio ``1 / (1 + exp((d - d50) / width))`` at distance(s) ``d`` (metres)."""
    z = np.clip((np.asarray(d, dtype=np.float64) - d50) / width, -700.0, 700.0)  # avoid exp overflow
    return 1.0 / (1.0 + np.exp(z))


def ge_stationary_bad(p_gb: float, p_bg: float) -> float:
    """Stationary probability of the bad state, ``pi_B = p_gb / (p_gb + p_bg)``."""
    return p_gb / (p_gb + p_bg)


def ge_loss_rate(cfg: LossConfig) -> float:
    """Stationary Gilbert-Elliott loss rate ``pi_G * loss_good + pi_B * loss_bad``."""
    pb = ge_stationary_bad(cfg.p_gb, cfg.p_bg)
    return (1.0 - pb) * cfg.loss_good + pb * cfg.loss_bad


def expected_loss(cfg: LossConfig, distance_m: float = 0.0) -> float:
    """Long-run loss probability of a link at ``distance_m`` under ``cfg`` (analytical)."""
    if cfg.model == "none":
        return 0.0
    if cfg.model == "bernoulli":
        return cfg.p_loss
    if cfg.model == "gilbert_elliott":
        return ge_loss_rate(cfg)
    keep = float(logistic_pdr(distance_m, cfg.d50_m, cfg.width_m))
    if cfg.bursty:
        keep *= 1.0 - ge_loss_rate(cfg)
    return 1.0 - keep


class LossModel(Protocol):
    """Decides which receivers of one broadcast packet (or of a burst of fragments) lose it."""

    def lost(self, src: int, dst: np.ndarray, dist: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Boolean mask over ``dst`` (receiver indices, ascending) of receivers that lose the packet.

        Args:
            src: sender index.
            dst: (R,) receiver indices, in range and present.
            dist: (R,) sender-receiver distances, metres.
            rng: the channel's generator.
        """
        ...

    def lost_burst(self, src: int, dst: np.ndarray, dist: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, R) mask: which of ``n`` consecutive fragments from ``src`` each receiver loses.

        The same law as ``n`` calls of :meth:`lost` in a row (per-link state stepped per fragment),
        drawn in one pass.
        """
        ...


class NoLoss:
    """Every in-range packet is delivered."""

    def __init__(self, cfg: LossConfig, n_agents: int) -> None:
        del cfg, n_agents

    def lost(self, src: int, dst: np.ndarray, dist: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return np.zeros(dst.shape[0], dtype=bool)

    def lost_burst(self, src: int, dst: np.ndarray, dist: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        return np.zeros((n, dst.shape[0]), dtype=bool)


class BernoulliLoss:
    """I.i.d. loss with probability ``p_loss`` per packet per receiver."""

    def __init__(self, cfg: LossConfig, n_agents: int) -> None:
        del n_agents
        self.p = cfg.p_loss

    def lost(self, src: int, dst: np.ndarray, dist: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return rng.random(dst.shape[0]) < self.p

    def lost_burst(self, src: int, dst: np.ndarray, dist: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        return rng.random((n, dst.shape[0])) < self.p


class GilbertElliottLoss:
    """Two-state (good/bad) Markov loss per directed link (src, dst), stepped once per packet on the link.

    A link's state is drawn from the stationary distribution on its first packet, so
    measured rates are stationary from the start. Per packet: transition first
    (G->B with ``p_gb``, B->G with ``p_bg``), then loss with the new state's probability.
    With ``loss_good = 0, loss_bad = 1`` loss bursts are exactly the bad sojourns:
    geometric with mean ``1 / p_bg`` packets.
    """

    def __init__(self, cfg: LossConfig, n_agents: int) -> None:
        self.cfg = cfg
        self.bad = np.zeros((n_agents, n_agents), dtype=bool)
        self.started = np.zeros((n_agents, n_agents), dtype=bool)
        self.pi_bad = ge_stationary_bad(cfg.p_gb, cfg.p_bg)

    def lost(self, src: int, dst: np.ndarray, dist: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        u_state, u_loss = rng.random((2, dst.shape[0]))
        bad = self.bad[src, dst]
        new = ~self.started[src, dst]
        # Fresh links: stationary draw. Others: one Markov step.
        stepped = np.where(bad, u_state >= self.cfg.p_bg, u_state < self.cfg.p_gb)
        bad = np.where(new, u_state < self.pi_bad, stepped)
        self.bad[src, dst] = bad
        self.started[src, dst] = True
        return u_loss < np.where(bad, self.cfg.loss_bad, self.cfg.loss_good)

    def lost_burst(self, src: int, dst: np.ndarray, dist: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` Markov steps per link at once.

        A step's uniform ``u`` either sets the state (bad if ``p_bg <= u < p_gb``, good if ``p_gb <= u < p_bg``),
        keeps it (``u >= max(p_gb, p_bg)``) or flips it (``u < min(p_gb, p_bg)``); so the state after step
        ``t`` is the value of the last setting step before it, flipped once per flipping step since.
        """
        r = dst.shape[0]
        if n == 0 or r == 0:
            return np.zeros((n, r), bool)
        u_state, u_loss = rng.random((2, n, r))
        cfg = self.cfg
        bad0 = self.bad[src, dst]
        new = ~self.started[src, dst]
        set_bad = (u_state >= cfg.p_bg) & (u_state < cfg.p_gb)
        set_good = (u_state >= cfg.p_gb) & (u_state < cfg.p_bg)
        flip = (u_state < cfg.p_gb) & (u_state < cfg.p_bg)
        # A fresh link's first step is the stationary draw: it sets the state.
        first_bad = u_state[0] < self.pi_bad
        set_bad[0] = np.where(new, first_bad, set_bad[0])
        set_good[0] = np.where(new, ~first_bad, set_good[0])
        flip[0] &= ~new
        setting = set_bad | set_good
        steps = np.arange(n)[:, None]
        last = np.maximum.accumulate(np.where(setting, steps, -1), axis=0)  # (n, r) last setting step, -1 none
        flips = np.cumsum(flip, axis=0)
        base = np.where(last >= 0, set_bad[np.maximum(last, 0), np.arange(r)[None, :]], bad0[None, :])
        flips_before = np.where(last >= 0, flips[np.maximum(last, 0), np.arange(r)[None, :]], 0)
        bad = base ^ ((flips - flips_before) % 2 == 1)
        self.bad[src, dst] = bad[-1]
        self.started[src, dst] = True
        return u_loss < np.where(bad, cfg.loss_bad, cfg.loss_good)


class DistanceLoss:
    """Loss with probability ``1 - PDR(d)`` (logistic curve), optionally combined with Gilbert-Elliott bursts."""

    def __init__(self, cfg: LossConfig, n_agents: int) -> None:
        self.cfg = cfg
        self.ge = GilbertElliottLoss(cfg, n_agents) if cfg.bursty else None

    def lost(self, src: int, dst: np.ndarray, dist: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        lost = rng.random(dst.shape[0]) >= logistic_pdr(dist, self.cfg.d50_m, self.cfg.width_m)
        if self.ge is not None:
            lost |= self.ge.lost(src, dst, dist, rng)
        return lost

    def lost_burst(self, src: int, dst: np.ndarray, dist: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        lost = rng.random((n, dst.shape[0])) >= logistic_pdr(dist, self.cfg.d50_m, self.cfg.width_m)[None, :]
        if self.ge is not None:
            lost |= self.ge.lost_burst(src, dst, dist, n, rng)
        return lost


#: Loss model classes by :attr:`LossConfig.model` name.
LOSS_MODELS: dict[str, type] = {
    "none": NoLoss,
    "bernoulli": BernoulliLoss,
    "gilbert_elliott": GilbertElliottLoss,
    "distance": DistanceLoss,
}


def make_loss_model(cfg: LossConfig, n_agents: int) -> LossModel:
    """Instantiate the model ``cfg.model`` for ``n_agents`` agents (per-link state sized A x A)."""
    if n_agents < 1 or not math.isfinite(n_agents):
        raise ValueError(f"n_agents must be >= 1, got {n_agents}")
    return LOSS_MODELS[cfg.model](cfg, n_agents)
