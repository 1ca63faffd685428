"""Background V2X stations: the traffic around the agents that loads the same radio channel.

Every vehicle that is not a connected agent is a V2X station with probability ``penetration``
(drawn once per vehicle id and episode, from the channel's own random stream). An equipped
station sends Cooperative Awareness Messages (CAM, ETSI EN 302 637-2) and, with
``model = "cam_cpm"``, Collective Perception Messages (CPM, ETSI TS 103 324). Stations are
handled in aggregate: each is a flow of packets with a rate (packets/s) and a mean airtime,
recomputed every frame from the vehicle's dynamics; the channel turns the flows into channel
busy ratio, CSMA deferral of the agents' own transmissions and collision losses
(:mod:`refpts_env.comm.contention`).

CAM generation (``generation = "etsi"``, EN 302 637-2 V1.4.1 6.1.3): checked every
``T_CheckCamGen`` = 100 ms; a CAM is due when the heading changed by more than 4 degrees, the
position by more than 4 m or the speed by more than 0.5 m/s since the last CAM, and at the latest
``T_GenCamMax`` = 1 s after it; never more often than ``T_GenCamMin`` = 100 ms. From each vehicle's
speed ``v``, acceleration ``a`` and yaw rate ``w`` (finite differences between frames) the interval is
``T = clip(ceil_100ms(min(4 / v, 0.5 / |a|, 4 deg / |w|)), 0.1, 1.0)``. The low-frequency container
is added at most every 500 ms, so a fraction ``min(1, T / 0.5)`` of CAMs carries it. Sizes: 41 B
with the high-frequency container only, 190 B with the low-frequency container (DESIGN.md: ~190-300 B
typical), plus the IEEE 1609.2 / ETSI TS 103 097 security envelope: 94 B with a digest signer, 129 B
more when the full certificate is attached (about once a second). ``generation = "fixed"``: every
station sends at ``cam_rate_hz`` with the low-frequency share of that rate.

CPM (TS 103 324 V2.1.1): generated every ``T_GenCpm`` = 100 ms when an object is due; an object is
included when it moved more than 4 m, changed speed by more than 0.5 m/s or heading by more than
4 degrees, or 1 s after it was last included. Perceived objects are the vehicles within
``cpm_range_m`` (no occlusion: an aggregate's assumption). Sizes measured with asn1tools on the
ETSI ASN.1 (DESIGN.md): 30 B of header, management and originating-vehicle containers, 23 B per
object with yaw and size; messages above ``mtu_cpm_bytes`` (1,394 B, Artery's cap) are split.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from types import ModuleType
from typing import Literal

import numpy as np

from refpts_env.config import check_choice, check_range
from refpts_env.frozen import frozen_record
from refpts_env.kernels import f64, radio_kernels
from refpts_env.types import WorldState

_CHECK_S = 0.1  # T_CheckCamGen = T_GenCpm = T_GenCamMin
_MAX_S = 1.0  # T_GenCamMax, and the CPM object re-inclusion period
_HEADING_RAD = math.radians(4.0)
_POS_M, _SPEED_MPS = 4.0, 0.5


@dataclass(frozen=True)
class BackgroundConfig:
    """Background V2X stations (see the module docstring for the rules and sources).

    Attributes:
        model: ``"none"``, ``"cam"`` or ``"cam_cpm"``.
        generation: ``"etsi"`` (EN 302 637-2 dynamics rules) or ``"fixed"`` (``cam_rate_hz``).
        cam_rate_hz: CAM rate of every station with ``generation = "fixed"``, 1-10 Hz.
        cam_hf_bytes: CAM with the basic and high-frequency containers, bytes.
        cam_lf_bytes: CAM that also carries the low-frequency container, bytes.
        lf_interval_s: the low-frequency container is included at most this often.
        security_bytes: signature envelope per message with a digest signer, bytes.
        certificate_bytes: extra bytes when the full certificate is attached.
        certificate_interval_s: how often the certificate is attached.
        cpm_range_m: range of a background station's sensors for its CPM, metres.
        cpm_header_bytes: CPM header, management and originating-vehicle containers, bytes.
        cpm_object_bytes: bytes per perceived object (position, velocity, yaw, size).
        mtu_cpm_bytes: largest CPM packet; bigger CPMs are split.
    """

    model: Literal["none", "cam", "cam_cpm"] = "none"
    generation: Literal["etsi", "fixed"] = "etsi"
    cam_rate_hz: float = 10.0
    cam_hf_bytes: int = 41
    cam_lf_bytes: int = 190
    lf_interval_s: float = 0.5
    security_bytes: int = 94
    certificate_bytes: int = 129
    certificate_interval_s: float = 1.0
    cpm_range_m: float = 100.0
    cpm_header_bytes: int = 30
    cpm_object_bytes: int = 23
    mtu_cpm_bytes: int = 1394

    def __post_init__(self) -> None:
        p = "comm.channel.background."
        check_choice(p + "model", self.model, ("none", "cam", "cam_cpm"))
        check_choice(p + "generation", self.generation, ("etsi", "fixed"))
        check_range(p + "cam_rate_hz", self.cam_rate_hz, 1.0, 10.0)
        for name in ("cam_hf_bytes", "cam_lf_bytes", "cpm_header_bytes", "cpm_object_bytes", "mtu_cpm_bytes"):
            check_range(p + name, getattr(self, name), 1, 65535)
        for name in ("security_bytes", "certificate_bytes"):
            check_range(p + name, getattr(self, name), 0, 65535)
        check_range(p + "lf_interval_s", self.lf_interval_s, 0.1, 10.0)
        check_range(p + "certificate_interval_s", self.certificate_interval_s, 0.1, 60.0)
        check_range(p + "cpm_range_m", self.cpm_range_m, 0.0, 1000.0, lo_open=True)

    @property
    def enabled(self) -> bool:
        """Whether background stations exist (``model != "none"``)."""
        return self.model != "none"


@dataclass(frozen=True, eq=False)
class Flows:
    """Packet flows of the equipped background stations in one frame (K flows, a station may have two).

    Attributes:
        xy: (K, 2) station positions, world frame.
        height: (K,) antenna heights, m.
        rate: (K,) packets per second.
        payload: (K,) mean payload bytes per packet (before the channel's per-packet overhead).
        n_stations: equipped stations.
    """

    xy: np.ndarray
    height: np.ndarray
    rate: np.ndarray
    payload: np.ndarray
    n_stations: int

    @staticmethod
    def empty() -> Flows:
        """No background traffic."""
        z = np.zeros(0)
        return Flows(np.zeros((0, 2)), z, z, z, 0)


def equipped_mask(ids: np.ndarray, key: int, penetration: float) -> np.ndarray:
    """Which vehicle ids carry a V2X station: a hash of (id, episode key) below ``penetration``.

    Compiled when numba is installed (:mod:`~refpts_env.comm._radio_kernels`: the same integers), else
    :func:`equipped_mask_numpy`.
    """
    kernels = radio_kernels()
    if kernels is None:
        return equipped_mask_numpy(ids, key, penetration)
    ids = np.ascontiguousarray(ids, dtype=np.int64)
    out = np.empty(ids.shape, bool)
    kernels.equipped(ids.reshape(-1), np.uint64(key), float(penetration), out.reshape(-1))
    return out


def equipped_mask_numpy(ids: np.ndarray, key: int, penetration: float) -> np.ndarray:
    """:func:`equipped_mask` in numpy (no numba; the kernel's reference)."""
    with np.errstate(over="ignore"):
        z = np.asarray(ids, dtype=np.int64).astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15) ^ np.uint64(key)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z ^= z >> np.uint64(31)
    return (z >> np.uint64(11)).astype(np.float64) * (1.0 / 2.0**53) < penetration


def _interval(v: np.ndarray, a: np.ndarray, w: np.ndarray) -> np.ndarray:
    """EN 302 637-2 generation interval from speed, |acceleration| and |yaw rate| (see the module docstring)."""
    with np.errstate(divide="ignore"):
        t = np.minimum(np.minimum(_POS_M / v, _SPEED_MPS / a), _HEADING_RAD / w)
    t = np.ceil(np.minimum(t, _MAX_S) / _CHECK_S - 1e-9) * _CHECK_S
    return np.clip(t, _CHECK_S, _MAX_S)


def _rotation(d: np.ndarray) -> np.ndarray:
    """``np.angle(np.exp(1j * d))``: heading changes ``d`` wrapped to (-pi, pi] (np.angle's own arctan2 of the
    parts, without its Python checks: the same values)."""
    z = np.exp(1j * d)
    return np.arctan2(z.imag, z.real)


def _cam_sizes(cfg: BackgroundConfig, t_gen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """CAM rate and mean size (bytes) of stations generating every ``t_gen`` seconds."""
    lf = np.minimum(1.0, t_gen / cfg.lf_interval_s)
    cert = np.minimum(1.0, t_gen / cfg.certificate_interval_s)
    cam = cfg.cam_hf_bytes + (cfg.cam_lf_bytes - cfg.cam_hf_bytes) * lf + cfg.security_bytes
    cam = cam + cfg.certificate_bytes * cert
    return 1.0 / t_gen, cam


def cam_flows(cfg: BackgroundConfig, v: np.ndarray, a: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """CAM rate (1/s) and mean size (bytes) of ETSI-generation stations from speed, |acceleration|, |yaw rate|.

    Compiled when numba is installed (:mod:`~refpts_env.comm._radio_kernels`: the same floats), else
    :func:`cam_flows_numpy`.

    Args:
        cfg: what the stations send.
        v, a, w: (S,) speed (m/s), |acceleration| (m/s^2) and |yaw rate| (rad/s) of each station.
    """
    kernels = radio_kernels()
    if kernels is None:
        return cam_flows_numpy(cfg, v, a, w)
    rate, cam = np.empty(len(v)), np.empty(len(v))
    kernels.cam_flows(f64(v), f64(a), f64(w), _cam_consts(cfg), rate, cam)
    return rate, cam


@functools.lru_cache(maxsize=16)
def _cam_consts(cfg: BackgroundConfig) -> np.ndarray:
    """The CAM kernel's constants of ``cfg`` (once per configuration; do not modify)."""
    consts = np.array(
        [
            _POS_M, _SPEED_MPS, _HEADING_RAD, _MAX_S, _CHECK_S, cfg.lf_interval_s, cfg.certificate_interval_s,
            cfg.cam_hf_bytes, cfg.cam_lf_bytes - cfg.cam_hf_bytes, cfg.security_bytes, cfg.certificate_bytes,
        ],
        dtype=np.float64,
    )  # fmt: skip
    return consts


def cam_flows_numpy(
    cfg: BackgroundConfig, v: np.ndarray, a: np.ndarray, w: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`cam_flows` in numpy (no numba; the kernel's reference)."""
    return _cam_sizes(cfg, _interval(v, a, w))


class BackgroundStations:
    """The equipped background vehicles of one episode and their per-frame flows.

    Args:
        cfg: what the stations send.
        penetration: share of background vehicles that are stations, in [0, 1].
        key: 64-bit episode key (from the channel's random stream) for the equipped draw.
    """

    def __init__(self, cfg: BackgroundConfig, penetration: float, key: int) -> None:
        self.cfg = cfg
        self.penetration = float(penetration)
        self.key = int(key)
        self._prev: tuple[float, np.ndarray, np.ndarray, np.ndarray] | None = None  # time, ids, speed, yaw
        self._eq: tuple[bytes, np.ndarray] | None = None  # the last ids and their equipped mask

    # Per-frame lookups kept while they hold (class defaults: stations pickled before they existed): the last
    # agent mask and its background rows; the equipped mask and background rows they were made for, whether
    # any and all are equipped, and the equipped rows.
    _bg: tuple[bytes, np.dtype, np.ndarray] | None = None
    _eq_rows: tuple[np.ndarray, np.ndarray, bool, bool, np.ndarray] | None = None

    @functools.cached_property
    def _consts(self) -> np.ndarray:
        """:func:`_cam_consts` of the stations' configuration, kept (its lookup hashes the configuration)."""
        return _cam_consts(self.cfg)

    def _equipped_rows(self, ids: np.ndarray, bg: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool, bool, np.ndarray]:
        """``(equipped mask, bg, any equipped, all equipped, equipped rows)`` of the background rows ``bg`` (vehicle
        ids ``ids``), kept while they hold: the same vehicles as last frame, the same draw."""
        key = ids.dtype.str.encode() + ids.tobytes()
        if self._eq is None or self._eq[0] != key:
            self._eq = (key, equipped_mask(ids, self.key, self.penetration))
        eq = self._eq[1]
        if self._eq_rows is None or self._eq_rows[0] is not eq or self._eq_rows[1] is not bg:
            k = int(np.count_nonzero(eq))  # (one count answers both any() and all())
            self._eq_rows = (eq, bg, k > 0, k == eq.size, bg[eq])
        return self._eq_rows

    def flows(self, world: WorldState) -> Flows:
        """The flows of this frame (call once per frame, in time order: dynamics use the previous call)."""
        cfg = self.cfg
        agent = world.is_agent
        if self._bg is None or self._bg[0] != agent.tobytes() or self._bg[1] != agent.dtype:
            self._bg = (agent.tobytes(), agent.dtype, np.flatnonzero(~agent.astype(bool)))
        bg = self._bg[2]  # the same agent rows as last frame: the same background rows
        ids = world.ids[bg]
        kernels = radio_kernels()
        if kernels is not None and cfg.model == "cam" and cfg.generation == "etsi":
            f = self._cam_flows_compiled(kernels, world, bg, ids)
            if f is not None:
                return f
        speed = np.hypot(world.vel[bg, 0], world.vel[bg, 1])
        yaw = world.yaw[bg]
        acc, yrate = self._rates(float(world.time), ids, speed, yaw)
        self._prev = (float(world.time), ids, speed, yaw)  # (fancy-indexed: copies, not views of the world)
        eq, _, any_eq, all_eq, rows = self._equipped_rows(ids, bg)
        if not any_eq or not cfg.enabled:
            return Flows.empty()
        xy = world.pos[rows, :2]
        height = world.size[rows, 2]
        if cfg.generation == "fixed":
            rate, cam = _cam_sizes(cfg, np.full(rows.size, 1.0 / cfg.cam_rate_hz))
        elif all_eq:  # every station equipped: the arrays as they are
            rate, cam = cam_flows(cfg, speed, acc, yrate)
        else:
            rate, cam = cam_flows(cfg, speed[eq], acc[eq], yrate[eq])
        parts = [(xy, height, rate, cam)]
        if cfg.model != "cam_cpm":  # one part: its arrays (fresh ones, not views of the world) as they are
            return Flows(xy, height, rate, cam, int(rows.size))
        parts.append(self._cpm(world, rows, xy, height))
        return Flows(
            np.concatenate([p[0] for p in parts]),
            np.concatenate([p[1] for p in parts]),
            np.concatenate([p[2] for p in parts]),
            np.concatenate([p[3] for p in parts]),
            int(rows.size),
        )

    def _cam_flows_compiled(
        self, kernels: ModuleType, world: WorldState, bg: np.ndarray, ids: np.ndarray
    ) -> Flows | None:
        """:meth:`flows` of ETSI CAM stations, all equipped, with its gathers, CAM sizes and (the same stations as
        last frame, one step later) rates compiled (:mod:`~refpts_env.comm._radio_kernels`: the same floats;
        ``hypot``, :func:`_rotation` and the sort of last frame's ids for matching changed rows stay in numpy);
        None (nothing done) when some station is not equipped or the world's arrays are not float64."""
        vel, yaw_w, pos, size = world.vel, world.yaw, world.pos, world.size
        f8 = np.float64
        if vel.dtype != f8 or yaw_w.dtype != f8 or pos.dtype != f8 or size.dtype != f8:
            return None
        _, _, any_eq, all_eq, rows = self._equipped_rows(ids, bg)
        if not (any_eq and all_eq):  # (none equipped, or no station at all: numpy's Flows.empty)
            return None
        vel, yaw_w = np.ascontiguousarray(vel), np.ascontiguousarray(yaw_w)
        pos, size = np.ascontiguousarray(pos), np.ascontiguousarray(size)
        t = float(world.time)
        n = bg.size
        # The previous frame's time, speeds and headings where its stations are these, row for row.
        t0, psp, pyaw = math.nan, None, None
        if self._prev is not None:
            t0, pid, psp, pyaw = self._prev
            if not (n > 0 and pid.size == n and pid.dtype == ids.dtype and pid.tobytes() == ids.tobytes()):
                psp = pyaw = None
        vx, vy, yaw, d = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
        turned = np.empty(n, np.int64)
        m = kernels.station_motion(vel, yaw_w, bg, np.zeros(n) if pyaw is None else pyaw, vx, vy, yaw, d, turned)
        speed = np.hypot(vx, vy)
        acc, yrate, rate, cam = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
        xy, height = np.empty((n, 2)), np.empty(n)
        consts = self._consts
        dt = t - t0
        if psp is not None and dt > 0.0 and math.isfinite(dt):
            turned = turned[:m]
            rot = _rotation(d[turned])  # _rates' rotation of the changed headings
            kernels.station_cams(
                speed, psp, dt, turned, rot, consts, pos, size, rows, acc, yrate, rate, cam, xy, height
            )  # fmt: skip
        elif self._prev is not None and self._prev[1].size > 0 and dt > 0.0 and math.isfinite(dt) and n > 0:
            # Other stations than last frame's (some came or left): matched by id as _rates matches them.
            turned, rot = self._matched_rates(kernels, ids, speed, yaw, dt, acc)
            kernels.station_turned_cams(
                speed, dt, turned, rot, consts, pos, size, rows, acc, yrate, rate, cam, xy, height
            )  # fmt: skip
        else:  # first stations, or no usable time step: _rates' numpy path
            acc, yrate = self._rates(t, ids, speed, yaw)
            kernels.station_cams_of(speed, f64(acc), f64(yrate), consts, pos, size, rows, rate, cam, xy, height)
        self._prev = (t, ids, speed, yaw)
        return frozen_record(Flows, xy=xy, height=height, rate=rate, payload=cam, n_stations=n)  # (Flows(...))

    def _matched_rates(
        self, kernels: ModuleType, ids: np.ndarray, speed: np.ndarray, yaw: np.ndarray, dt: float, acc: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`_rates` of stations other than last frame's, matched by id, compiled: fills ``acc`` (|acceleration|)
        and returns the matched stations whose heading changed and their rotations (numpy's ``angle(exp(1j d))``;
        the others' yaw rate is +0.0, new stations' both are 0)."""
        assert self._prev is not None
        _, pid, psp, pyaw = self._prev
        order = np.argsort(pid, kind="stable")
        j = order[np.minimum(np.searchsorted(pid, ids, sorter=order), pid.size - 1)]
        d, turned = np.empty(ids.size), np.empty(ids.size, np.int64)
        m = kernels.station_match(ids, pid, j, speed, psp, yaw, pyaw, dt, acc, d, turned)
        return turned[:m], _rotation(d[:m])

    def _rates(self, t: float, ids: np.ndarray, speed: np.ndarray, yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """|acceleration| and |yaw rate| of each vehicle since the previous frame (0 for new vehicles)."""
        if self._prev is None:
            return np.zeros(ids.size), np.zeros(ids.size)
        t0, pid, psp, pyaw = self._prev
        dt = t - t0
        if dt <= 0.0 or pid.size == 0:
            return np.zeros(ids.size), np.zeros(ids.size)
        if pid.size == ids.size and pid.dtype == ids.dtype and pid.tobytes() == ids.tobytes():  # the same rows
            # Every vehicle seen, row for row: the same elementwise values without the masks. A heading that did
            # not change (most, on a road) has |angle(exp(0j))| / dt = +0.0: the rotation only for the others.
            d = yaw - pyaw
            if math.isfinite(dt):  # (dt > 0 here)
                turned = d != 0.0
                yrate = np.zeros(ids.size)
                yrate[turned] = np.abs(_rotation(d[turned])) / dt
            else:
                yrate = np.abs(_rotation(d)) / dt
            return np.abs(speed - psp) / dt, yrate
        acc, yrate = np.zeros(ids.size), np.zeros(ids.size)
        order = np.argsort(pid, kind="stable")
        at = np.minimum(np.searchsorted(pid, ids, sorter=order), pid.size - 1)
        j = order[at]
        seen = pid[j] == ids
        acc[seen] = np.abs(speed[seen] - psp[j[seen]]) / dt
        dyaw = _rotation(yaw[seen] - pyaw[j[seen]])
        yrate[seen] = np.abs(dyaw) / dt
        return acc, yrate

    def _cpm(
        self, world: WorldState, rows: np.ndarray, xy: np.ndarray, height: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """CPM flows of the stations ``rows``: rate and mean size from the objects they perceive."""
        cfg = self.cfg
        all_xy = world.pos[:, :2]
        v = np.hypot(world.vel[:, 0], world.vel[:, 1])
        obj_rate = 1.0 / _interval(v, np.zeros_like(v), np.zeros_like(v))  # inclusions per second per object
        d2 = ((xy[:, None, :] - all_xy[None, :, :]) ** 2).sum(axis=2)
        seen = d2 <= cfg.cpm_range_m**2
        seen[np.arange(rows.size), rows] = False
        per_check = (seen * obj_rate[None, :]).sum(axis=1) * _CHECK_S  # objects per CPM opportunity
        p_any = 1.0 - np.prod(np.where(seen, 1.0 - obj_rate[None, :] * _CHECK_S, 1.0), axis=1)
        cpm_rate = p_any / _CHECK_S
        with np.errstate(divide="ignore", invalid="ignore"):
            objs = np.where(p_any > 0, per_check / p_any, 0.0)
        size = cfg.cpm_header_bytes + cfg.security_bytes + cfg.cpm_object_bytes * objs
        packets = np.maximum(1.0, np.ceil(size / cfg.mtu_cpm_bytes))
        return xy, height, cpm_rate * packets, size / packets


__all__ = [
    "BackgroundConfig",
    "BackgroundStations",
    "Flows",
    "cam_flows",
    "cam_flows_numpy",
    "equipped_mask",
    "equipped_mask_numpy",
]
