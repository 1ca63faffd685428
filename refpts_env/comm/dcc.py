"""ETSI reactive Decentralized Congestion Control for the agents' transmitters.

ETSI TS 102 687 V1.2.1 (2018-04), Annex A, Table A.2 (reactive approach, packets of at most 0.5 ms on
air): the channel busy ratio (CBR) selects a state and each state a minimum gap ``T_off`` between the
end of a station's transmission and the start of its next one:

========== ============ ==========
state      CBR          T_off
========== ============ ==========
Relaxed    < 0.30       100 ms
Active 1   0.30 - 0.40  200 ms
Active 2   0.40 - 0.50  400 ms
Active 3   0.50 - 0.65  500 ms
Restrictive >= 0.65     1,000 ms
========== ============ ==========

The same intervals are used by ms-van3t's OSCAR DCC and the thresholds by Sepulcre et al.'s DCC-ns3 module.
The CBR is smoothed as DCC-ns3 does, ``CBR_its = 0.5 CBR_its + 0.5 CBR_measured``, once per channel report
(each frame), and the state moves at most one state per update towards the smoothed value's state (as
DCC-ns3's state machine does).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from refpts_env.config import ConfigError, check_range


@dataclass(frozen=True)
class DccConfig:
    """Reactive DCC of the agents (see the module docstring).

    Attributes:
        enabled: apply DCC gaps to the agents' transmissions.
        cbr_thresholds: upper CBR bounds of the states below the most restrictive one, ascending.
        t_off_s: minimum gap per state (one more entry than ``cbr_thresholds``), seconds, ascending.
        smoothing: weight of the previous smoothed CBR, in [0, 1).
    """

    enabled: bool = False
    cbr_thresholds: tuple[float, ...] = (0.30, 0.40, 0.50, 0.65)
    t_off_s: tuple[float, ...] = (0.1, 0.2, 0.4, 0.5, 1.0)
    smoothing: float = 0.5

    def __post_init__(self) -> None:
        p = "comm.channel.dcc."
        if len(self.t_off_s) != len(self.cbr_thresholds) + 1:
            raise ConfigError(f"{p}t_off_s must have one entry more than {p}cbr_thresholds")
        for i, c in enumerate(self.cbr_thresholds):
            check_range(f"{p}cbr_thresholds[{i}]", c, 0.0, 1.0)
        for i, t in enumerate(self.t_off_s):
            check_range(f"{p}t_off_s[{i}]", t, 0.0, 10.0)
        if list(self.cbr_thresholds) != sorted(self.cbr_thresholds) or list(self.t_off_s) != sorted(self.t_off_s):
            raise ConfigError(f"{p}cbr_thresholds and {p}t_off_s must be ascending")
        check_range(p + "smoothing", self.smoothing, 0.0, 1.0, hi_open=True)


class DccState:
    """Each agent's DCC state and the gap it imposes.

    Args:
        cfg: the DCC table.
        n_agents: number of agents.
    """

    def __init__(self, cfg: DccConfig, n_agents: int) -> None:
        self.cfg = cfg
        self.cbr = np.zeros(n_agents)
        self.state = np.zeros(n_agents, np.int64)
        self._t_off = np.asarray(cfg.t_off_s, dtype=np.float64)
        self._thr = np.asarray(cfg.cbr_thresholds, dtype=np.float64)

    def update(self, measured_cbr: np.ndarray) -> None:
        """Fold one window's CBR into the smoothed value and move each state one step towards its target."""
        a = self.cfg.smoothing
        self.cbr = a * self.cbr + (1.0 - a) * np.asarray(measured_cbr, dtype=np.float64)
        target = np.searchsorted(self._thr, self.cbr, side="right")
        self.state = self.state + np.sign(target - self.state)

    def t_off(self, agent: int) -> float:
        """The minimum gap (seconds) agent ``agent`` must leave after each transmission."""
        return float(self._t_off[self.state[agent]])


__all__ = ["DccConfig", "DccState"]
