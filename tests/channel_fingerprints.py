"""Seeded channel scenarios and the digest of everything they observe (the channel's bit-identity oracle).

Each scenario drives one :class:`~refpts_env.comm.channel.Channel` through frames of a moving highway
scene (packets, sized payloads or both; agents leaving and coming back; receivers out of range) and
hashes every value the channel hands out: deliveries, payload deliveries (heads and bytes), reports,
the read-only views (backlog, pending, busy ratio, recent delivery ratio) and the final states of its
random streams. ``python tests/channel_fingerprints.py`` prints the digests (to record them from a
reference checkout: run it with that checkout's interpreter).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from typing import Any

import numpy as np

from refpts_env.comm.background import BackgroundConfig
from refpts_env.comm.channel import Channel, ChannelConfig
from refpts_env.comm.contention import ContentionConfig
from refpts_env.comm.dcc import DccConfig
from refpts_env.comm.loss import LossConfig
from refpts_env.comm.payloads import GridTiling, PolarTiling, SizedPayload, dense_payload, points_payload
from refpts_env.comm.propagation import PropagationConfig
from refpts_env.types import AgentStates, WorldState

_A = 4
_RADIO = {
    "penetration": 1.0,
    "background": BackgroundConfig(model="cam"),
    "propagation": PropagationConfig(model="3gpp"),
    "contention": ContentionConfig(model="sepulcre"),
}

#: name -> (channel settings, traffic: "packets", "bev", "mixed", "points", "rand").
SCENARIOS: dict[str, tuple[dict[str, Any], str]] = {
    "default-packets": ({}, "packets"),
    "default-bev": ({}, "bev"),
    "default-mixed": ({}, "mixed"),
    "per_sender-mixed": ({"medium": "per_sender"}, "mixed"),
    "inf-mixed": ({"capacity_bps": math.inf}, "mixed"),
    "inf-bev": ({"capacity_bps": math.inf}, "bev"),
    "inf-preamble-mixed": ({"capacity_bps": math.inf, "phy_preamble_s": 4e-5}, "mixed"),
    "3M-preamble-bev": ({"capacity_bps": 3e6, "phy_preamble_s": 4e-5}, "bev"),
    "bernoulli-trunc-mixed": ({"loss": LossConfig(model="bernoulli", p_loss=0.2), "jitter": "truncnormal"}, "mixed"),
    "ge-nojitter-rand": ({"loss": LossConfig(model="gilbert_elliott"), "jitter": "none"}, "rand"),
    "distance-bursty-mixed": ({"loss": LossConfig(model="distance", bursty=True, d50_m=60.0)}, "mixed"),
    "qbytes-mixed": ({"queue_limit_bytes": 20_000.0}, "mixed"),
    "age-latency-bev": ({"max_age_s": 0.1, "latency_s": 0.01, "queue_limit_s": 0.3}, "mixed"),
    "prop-packets": ({"propagation": PropagationConfig(model="3gpp")}, "packets"),
    "radio-packets": (_RADIO, "packets"),
    "radio-bev": (_RADIO, "bev"),
    "radio-per_sender-mixed": ({**_RADIO, "medium": "per_sender"}, "mixed"),
    "winner-cpm-mixed": (
        {
            **_RADIO,
            "background": BackgroundConfig(model="cam_cpm"),
            "propagation": PropagationConfig(model="winner_b1"),
        },
        "mixed",
    ),
    "dcc-bg-mixed": ({"background": BackgroundConfig(model="cam"), "dcc": DccConfig(enabled=True)}, "mixed"),
    "dcc-prop-bev": ({"propagation": PropagationConfig(model="3gpp"), "dcc": DccConfig(enabled=True)}, "bev"),
    "bg-stretch-bev": ({"background": BackgroundConfig(model="cam"), "penetration": 1.0}, "bev"),
    "bg-fixed-packets": ({"background": BackgroundConfig(model="cam", generation="fixed")}, "packets"),
    "radio-inf-bev": ({**_RADIO, "capacity_bps": math.inf}, "bev"),
    "range-points": ({"comm_range_m": 45.0, "loss": LossConfig(model="distance")}, "points"),
    "radio-rand": (_RADIO, "rand"),
    "short-queue-rand": ({"queue_limit_s": 0.02, "jitter": "truncnormal"}, "rand"),
    "radio-bernoulli-packets": ({**_RADIO, "loss": LossConfig(model="bernoulli", p_loss=0.2)}, "packets"),
    "radio-distance-trunc-rand": ({**_RADIO, "loss": LossConfig(model="distance"), "jitter": "truncnormal"}, "rand"),
}


def _world(t: float, n_bg: int, rng: np.random.Generator, present: np.ndarray) -> WorldState:
    """Agents 0-3 and ``n_bg`` background cars on a straight four-lane road, moving on."""
    n = _A + n_bg
    base = np.concatenate([[0.0, 25.0, 55.0, 90.0], (np.arange(n_bg) - n_bg / 2) * 9.0 + 4.0])
    x = base + 25.0 * t + rng.uniform(-0.5, 0.5, n)
    y = np.concatenate([[0.0, 3.5, -3.5, 7.0], np.where(np.arange(n_bg) % 3 == 0, 3.5, -3.5)])
    rows = np.where(present, np.arange(_A), -1)
    return WorldState(
        time=t,
        ids=np.arange(n),
        cls=np.zeros(n, np.int16),
        pos=np.column_stack([x, y, np.full(n, 0.8)]),
        yaw=rng.uniform(-0.05, 0.05, n),
        vel=np.column_stack([25.0 + rng.uniform(-2.0, 2.0, n), np.zeros(n)]),
        size=np.tile([4.6, 1.9, 1.6], (n, 1)),
        is_agent=np.arange(n) < _A,
        agent_rows=rows,
        agents=AgentStates(*[np.zeros(_A)] * 12),
    )


def _digest(h: Any, value: Any) -> None:
    if isinstance(value, (list, tuple)):
        h.update(b"L%d" % len(value))
        for v in value:
            _digest(h, v)
    elif isinstance(value, float):
        h.update(np.float64(value).tobytes())
    elif isinstance(value, np.ndarray):
        h.update(str(value.dtype).encode() + repr(value.shape).encode() + np.ascontiguousarray(value).tobytes())
    elif dataclasses.is_dataclass(value) and type(value).__name__ == "PayloadDelivery":
        _digest(h, [value.src, value.dst, value.pid, value.measured_at, value.new_bytes, value.head, value.arrived])
    elif dataclasses.is_dataclass(value):
        h.update(type(value).__name__.encode())
        for f in dataclasses.fields(value):
            h.update(f.name.encode())
            _digest(h, getattr(value, f.name))
    else:
        h.update(repr(value).encode())


def run_scenario(name: str, frames: int = 25) -> str:
    """The digest of scenario ``name`` (see :data:`SCENARIOS`)."""
    kw, traffic = SCENARIOS[name]
    cfg = ChannelConfig(**kw)
    seed = int.from_bytes(hashlib.sha256(name.encode()).digest()[:4], "little")
    ch = Channel(cfg, _A, np.random.default_rng(seed))
    rng = np.random.default_rng(seed + 1)
    h = hashlib.sha256()
    bev = dense_payload(GridTiling(200, 200, 0.512), 1024, 4)
    points = points_payload(PolarTiling.for_points(100.0, 400), 20_000, 16, 8)
    for f in range(frames):
        t = 0.2 * f
        present = np.ones(_A, bool)
        if f % 7 == 3:
            present[2] = False  # agent 2 leaves for a frame now and then
        world = _world(t, 40, rng, present)
        if cfg.radio_on:
            ch.set_scene(world)
        for s in np.flatnonzero(present).tolist():
            _digest(h, ch.recent_delivery_ratio(s))
            meas = max(0.0, t - 0.05 * (s % 2))
            if traffic in ("packets", "mixed"):
                pk = [bytes(int(rng.integers(1, 1399))) for _ in range(int(rng.integers(1, 9)))]
                ch.send(t, s, pk, measured_at=meas)
            if traffic in ("bev", "mixed") and (traffic == "bev" or s % 2 == 0):
                _digest(h, ch.send_payload(t, s, bev, measured_at=max(0.0, t - 0.03)))
            if traffic in ("rand", "mixed") and (traffic == "rand" or s % 2 == 1):
                n = int(rng.integers(1, 160))
                sizes = rng.integers(1, 1399, n).astype(np.int64)
                p = SizedPayload("bev_sparse", sizes, rng.permutation(n).astype(np.int64), int(sizes.sum()), n)
                _digest(h, ch.send_payload(t, s, p, measured_at=meas))
            if traffic == "points":
                _digest(h, ch.send_payload(t, s, points, measured_at=t))
            _digest(h, [ch.backlog_s(s), ch.pending])
        pos = world.pos[:_A, :2].copy()
        pos[~present] = np.nan
        _digest(h, ch.deliver(t + 0.05, pos, present))
        _digest(h, ch.payload_deliveries())
        _digest(h, ch.channel_busy_ratio())
        _digest(h, ch.frame_report())
    h.update(repr(ch._rng.bit_generator.state).encode())
    if ch._radio is not None:
        h.update(repr(ch._radio._rng.bit_generator.state).encode())
    return h.hexdigest()[:24]


if __name__ == "__main__":
    for scenario in SCENARIOS:
        print(f'    "{scenario}": "{run_scenario(scenario)}",')
