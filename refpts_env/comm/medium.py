"""The radio medium around the agents: link budgets, background load, busy ratio, contention, DCC.

:class:`Radio` is the channel's physical layer. Once per frame :meth:`Radio.set_scene` takes the
world (buildings, vehicles, background traffic); at each delivery :meth:`Radio.prepare` takes the
agents' positions and decides, for every agent-to-agent link, its condition (LOS / NLOSv / NLOS),
its shadowing (one Gauss-Markov process per pair, :mod:`refpts_env.comm.propagation`), its received
power and from it the per-packet losses: below the sensing threshold (SEN), frame errors at that SNR
(PRO), the receiver busy with a background packet (RXB) and collisions with background packets (COL,
:mod:`refpts_env.comm.contention`). Background stations (:mod:`refpts_env.comm.background`) also
occupy the medium: an agent's transmissions wait ``1 / (1 - CBR_bg)`` times their airtime (CSMA
defers while the medium is busy), and its reported channel busy ratio adds the agents' own airtime
it senses. DCC (:mod:`refpts_env.comm.dcc`) turns that busy ratio into a minimum gap per agent.

Without a propagation model links are in range or not (``comm_range_m``), nothing is lost here and
background stations are sensed within ``comm_range_m``.
"""

from __future__ import annotations

import functools
import math
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np
from scipy.special import ndtr

from refpts_env.comm.background import BackgroundStations, Flows
from refpts_env.comm.channel_config import ChannelError
from refpts_env.comm.contention import (
    CBR_CONSTS,
    ContentionModel,
    LinkContention,
    LinkGeometry,
    cbr_from_load,
    collision_probability,
    collision_probability_rows,
    exp_log1p_sum,
    unsaturated_load,
)
from refpts_env.comm.dcc import DccState
from refpts_env.comm.propagation import (
    FER_EBNO_DB,
    FER_TABLE,
    LOS,
    NLOS,
    NLOSV,
    blockage_params,
    distance_log10,
    ebno_offset_db,
    fer,
    lognormal_db,
    los_path_loss_db,
    mean_rx_dbm,
    segments_blocking,
    segments_cross,
    sensing_probability,
)
from refpts_env.frozen import frozen_record
from refpts_env.kernels import f64, radio_kernels
from refpts_env.perception.visibility import polygon_segments
from refpts_env.types import WorldState

if TYPE_CHECKING:
    from refpts_env.comm.channel import ChannelConfig

_MAX_DEFER_CBR = 0.95  # CSMA stretch is capped: the medium is never entirely taken


def _same_positions(a: np.ndarray, b: np.ndarray) -> bool:
    """``a.shape == b.shape and (a == b).all()``: whether paths computed at positions ``a`` hold at ``b``.

    Equal bytes (the usual case: the frame's scene at the delivery's positions) answer without numpy's
    comparison; paths of equal bytes are the same values anyway (NaN rows included)."""
    if a.shape != b.shape:
        return False
    if a.dtype == b.dtype and a.tobytes() == b.tobytes():
        return True
    return bool((a == b).all())


class Radio:
    """Physical layer of one channel (one episode).

    Args:
        cfg: the channel configuration.
        n_agents: number of agents A.
        rng: the radio's own generator (shadowing, blockage, packet errors).
        contention: a prebuilt contention model (its tables are costly); built on first use if None.
    """

    def __init__(
        self, cfg: ChannelConfig, n_agents: int, rng: np.random.Generator, contention: ContentionModel | None = None
    ) -> None:
        self.cfg = cfg
        self.prop = cfg.propagation
        self.n = n_agents
        self._rng = rng
        self._iu = np.triu_indices(n_agents, 1)
        self._z = np.zeros(self._iu[0].size)  # standardized shadowing per pair
        self._rel = np.full((self._iu[0].size, 2), np.nan)
        self._cond_prev = np.full(self._iu[0].size, -1)
        self._bg = (
            BackgroundStations(cfg.background, cfg.penetration, int(rng.integers(0, 2**63)))
            if cfg.background.enabled
            else None
        )
        self._contention = contention
        self.dcc = DccState(cfg.dcc, n_agents) if cfg.dcc.enabled else None
        self._world: WorldState | None = None
        self._seg_src: tuple[np.ndarray, ...] | None = None
        self._seg = np.zeros((0, 4))
        self.flows = Flows.empty()
        self.cbr_bg = np.zeros(n_agents)
        self._u_bg = np.zeros(n_agents)
        self.stretch = np.ones(n_agents)
        self._off = ebno_offset_db(self.prop, cfg.capacity_bps) - self.prop.noise_dbm if self.prop.enabled else 0.0
        # Per-delivery link state (A, A).
        self.power = np.full((n_agents, n_agents), np.inf)
        self.sensed = np.ones((n_agents, n_agents), bool)
        self._p_pro = np.zeros((n_agents, n_agents))
        self._cont: LinkContention | None = None
        # Directed links (every pair both ways) and their index: fixed for the episode.
        i, j = self._iu
        self._link_src, self._link_dst = np.concatenate([i, j]), np.concatenate([j, i])
        self._link_index = np.full((n_agents, n_agents), -1)
        self._link_index[self._link_src, self._link_dst] = np.arange(self._link_src.size)
        self._sigma_los = float(self.prop.sigma(np.array(LOS)))
        # The frame's agent-to-flow paths (positions, distances, conditions, mean power, sigma, sensing
        # probability) from set_scene, reused by a delivery at the same positions (same inputs, same values).
        self._paths: tuple[np.ndarray, ...] | None = None
        self._airtime_of: tuple[Flows, np.ndarray] | None = None
        # loss_probability's answers in this delivery: a sender's fragments share receivers and airtime.
        self._lp_cache: dict[tuple[int, bytes, bytes], tuple[np.ndarray, np.ndarray]] = {}
        # Per (sender, receivers) in this delivery: what does not depend on the airtime (packets differ in it).
        self._link_cache: dict[tuple[int, bytes], tuple[np.ndarray, ...]] = {}

    # All-LOS paths' conditions and sigmas (:meth:`_los_paths`; a class default: none yet, and radios pickled
    # before it existed).
    _los_of: tuple[np.ndarray, np.ndarray] | None = None

    @functools.cached_property
    def _consts(self) -> tuple[np.ndarray, np.ndarray]:
        """The constants of the compiled prepare (see ``_radio_kernels.pair_blockage`` and ``pair_power``): what
        the numpy path's expressions use, in their order."""
        prop = self.prop
        fc = prop.carrier_ghz
        if prop.environment == "highway":  # _los_db's terms
            los = (32.4, 20.0, 20.0 * math.log10(fc))
        else:
            los = (38.77, 16.7, 18.2 * math.log10(fc))
        nlos = (36.85, 30.0, 18.9 * math.log10(fc))  # path_loss_db's NLOS terms
        sig_los, sig_nlos = (prop.sigma_los_db, prop.sigma_nlos_db) if prop.shadowing else (0.0, 0.0)
        blockage = np.array([prop.min_antenna_height_m, prop.decorrelation_los_m, prop.decorrelation_nlos_m])
        tx = prop.tx_power_dbm + 2.0 * prop.antenna_gain_dbi
        power = np.array([tx, *los, *nlos, sig_los, sig_nlos, prop.sensing_dbm, self._off])
        return blockage, power

    @property
    def lossy(self) -> bool:
        """Whether the radio itself loses packets (a propagation model is set)."""
        return self.prop.enabled

    # ---------------------------------------------------------------- per frame
    def set_scene(self, world: WorldState) -> None:
        """The frame's world: buildings, blocking vehicles, background stations and their load.

        Raises:
            ChannelError: when the world's agents are not this radio's (``agent_rows`` of another length).
        """
        rows = world.agent_rows
        if rows.shape != (self.n,):
            raise ChannelError(f"the world has {rows.shape[0]} agent rows, the radio {self.n} agents")
        self._world = world
        if world.occluders is not self._seg_src:
            self._seg = polygon_segments(world.occluders) if world.occluders else np.zeros((0, 4))
            self._seg_src = world.occluders
        self.flows = self._bg.flows(world) if self._bg is not None else Flows.empty()
        kernels = radio_kernels()
        if kernels is not None:  # the expressions below compiled (the same floats), the product in numpy
            n = self.n
            xy, ok = np.empty((n, 2)), np.empty(n, bool)
            kernels.agent_xy(f64(world.pos), np.ascontiguousarray(rows, dtype=np.int64), xy, ok)
            f = self.flows
            k = f.rate.size
            air, load = np.empty(k), np.empty(k)
            cfg = self.cfg
            kernels.flow_airtime(
                f64(f.payload), f64(f.rate), float(cfg.overhead_bytes), float(cfg.capacity_bps),
                float(cfg.phy_preamble_s), air, load,
            )  # fmt: skip
            self._airtime_of = (f, air)
            u = self._flow_psr(xy) @ load  # unsaturated_load's product
            self._u_bg, self.cbr_bg, self.stretch = np.empty(n), np.empty(n), np.empty(n)
            kernels.cbr_stretch(u, ok, CBR_CONSTS, _MAX_DEFER_CBR, self._u_bg, self.cbr_bg, self.stretch)
            return
        xy = np.zeros((self.n, 2))
        ok = rows >= 0
        xy[ok] = world.pos[rows[ok], :2]
        self._u_bg = np.where(ok, unsaturated_load(self.flows.rate, self._flow_airtime(), self._flow_psr(xy)), 0.0)
        self.cbr_bg = cbr_from_load(self._u_bg)
        self.stretch = 1.0 / (1.0 - np.minimum(self.cbr_bg, _MAX_DEFER_CBR))

    def _flow_airtime(self) -> np.ndarray:
        hit = self._airtime_of
        if hit is None or hit[0] is not self.flows:  # once per frame's flows
            hit = self._airtime_of = (self.flows, self.cfg.airtime(self.flows.payload))
        return hit[1]

    def _flow_psr(self, xy: np.ndarray) -> np.ndarray:
        """(A, K) probability that each agent senses each background flow's packets."""
        f = self.flows
        self._paths = None
        if f.rate.size == 0:
            return np.zeros((xy.shape[0], 0))
        if not self.prop.enabled:
            d = np.hypot(xy[:, None, 0] - f.xy[None, :, 0], xy[:, None, 1] - f.xy[None, :, 1])
            return (d <= self.cfg.comm_range_m).astype(np.float64)
        d, cond, mu, sg, psr = self._paths_to_flows(xy)
        self._paths = (xy.copy(), d, cond, mu, sg, psr)
        return psr

    def _paths_to_flows(self, xy: np.ndarray) -> tuple[np.ndarray, ...]:
        """:meth:`_flow_paths` of agents at ``xy`` (A, 2): distances, conditions, mean powers, sigmas, PSRs.

        Every path LOS under a shadowed 3GPP model (the loaded highway's case): the offsets, the mean power and
        the sensing argument compiled (:mod:`~refpts_env.comm._radio_kernels`: the same floats), ``hypot``,
        ``log10`` and ``ndtr`` in numpy.
        """
        f = self.flows
        kernels = radio_kernels()
        sig = self._sigma_los
        if kernels is None or self.prop.model != "3gpp" or not sig > 0.0 or self._buildings_block():
            d = np.hypot(xy[:, None, 0] - f.xy[None, :, 0], xy[:, None, 1] - f.xy[None, :, 1])
            return self._flow_paths(xy, d)
        shape = (xy.shape[0], f.xy.shape[0])
        dx, dy, mu, z = np.empty(shape), np.empty(shape), np.empty(shape), np.empty(shape)
        kernels.offsets(f64(xy), f64(f.xy), dx, dy)
        d = np.hypot(dx, dy)
        kernels.los_sensing(distance_log10(d), self._consts[1], sig, mu, z)
        cond, sg = self._los_paths(shape)
        return d, cond, mu, sg, ndtr(z)  # sensing_probability's ndtr

    def _los_paths(self, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """(A, K) conditions (LOS) and shadowing sigmas of agent-to-flow paths that are all LOS, kept while the
        shape holds (read-only: shared between frames)."""
        hit = self._los_of
        if hit is None or hit[0].shape != shape:
            cond, sg = np.full(shape, LOS), np.full(shape, self._sigma_los)
            cond.flags.writeable = sg.flags.writeable = False
            hit = self._los_of = (cond, sg)
        return hit

    def _flow_paths(self, xy: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, ...]:
        """Paths from agents at ``xy`` to the flows at distances ``d`` (A, K): d, condition, mean power, sigma, PSR."""
        f = self.flows
        if self._buildings_block():
            cond = self._building_cond(np.repeat(xy, f.xy.shape[0], axis=0), np.tile(f.xy, (xy.shape[0], 1)))
            cond = cond.reshape(d.shape)
        else:  # every path LOS (no pair of paths to build): mean_rx_dbm's and sigma's LOS values
            prop = self.prop
            mu = prop.tx_power_dbm + 2.0 * prop.antenna_gain_dbi - los_path_loss_db(prop, d)
            sig = self._sigma_los
            return d, np.full(d.shape, LOS), mu, np.full(d.shape, sig), sensing_probability(prop, mu, sig)
        mu, sg = mean_rx_dbm(self.prop, d, cond), self.prop.sigma(cond)
        return d, cond, mu, sg, sensing_probability(self.prop, mu, sg)

    def _buildings_block(self) -> bool:
        """Whether buildings can turn a path NLOS (a model with NLOS, buildings on, and some in the scene)."""
        return bool(self.prop.buildings and self._seg.shape[0]) and self.prop.model != "winner_b1"

    def _building_cond(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        if not self._buildings_block():
            return np.full(a.shape[0], LOS)
        return np.where(segments_cross(a, b, self._seg), NLOS, LOS)

    # ---------------------------------------------------------------- per delivery
    def prepare(self, pos: np.ndarray, present: np.ndarray) -> None:
        """Link conditions, shadowing and loss probabilities of every agent pair at these positions.

        Draws a fixed number of normals per call (two per pair), so the stream does not depend on
        which links exist.
        """
        self._lp_cache = {}
        self._link_cache = {}
        if not self.prop.enabled:
            return
        i, j = self._iu
        npair = i.size
        # (Rows by index: unpacking iterates the array, several times slower for the same two views.)
        zz = self._rng.standard_normal((2, npair))
        z_new, z_blk = zz[0], zz[1]
        if npair == 0:
            return
        kernels = radio_kernels()
        w = self._world
        # Compiled where vehicles can block (the scene's usual case); otherwise the numpy path below.
        fused = w is not None and len(w) > 0 and self.prop.model != "winner_b1" and self.prop.vehicle_blockage
        if kernels is not None and fused:
            self._prepare_compiled(kernels, f64(pos), present, z_new, z_blk)
            return
        rel = pos[j] - pos[i]
        d = np.hypot(rel[:, 0], rel[:, 1])
        cond, mu_a, sig_a, active = self._pair_conditions(pos, i, j, d)
        moved = np.hypot(*(rel - self._rel).T)
        fin = np.isfinite(moved)  # never moved before (NaN): no correlation; the masked values are unused
        rho = np.where(fin, np.exp(-np.where(fin, moved, 0.0) / self.prop.decorrelation(cond)), 0.0)
        rho = np.where(cond == self._cond_prev, rho, 0.0)
        self._z = rho * self._z + np.sqrt(1.0 - rho * rho) * z_new
        self._rel, self._cond_prev = rel, cond
        prop = self.prop
        if self._buildings_block():
            loss = mean_rx_dbm(prop, d, cond) - prop.sigma(cond) * self._z
        else:  # no NLOS pair: mean_rx_dbm's and sigma's LOS values (NLOSv adds its loss below)
            mu = prop.tx_power_dbm + 2.0 * prop.antenna_gain_dbi - los_path_loss_db(prop, d)
            loss = mu - self._sigma_los * self._z
        extra = (cond == NLOSV) & active
        blk = np.where(extra, lognormal_db(mu_a, sig_a, z_blk), 0.0) if extra.any() else np.zeros(npair)
        p = np.full((self.n, self.n), -np.inf)
        p[i, j] = p[j, i] = loss - blk
        self.power = p
        self.sensed = p >= self.prop.sensing_dbm
        self._p_pro = np.where(self.sensed, fer(p + self._off), 1.0)
        self._cont = self._contention_links(pos, present, d, i, j) if self._use_contention() else None

    def _prepare_compiled(
        self,
        kernels: ModuleType,
        pos: np.ndarray,
        present: np.ndarray,
        z_new: np.ndarray,
        z_blk: np.ndarray,
    ) -> None:
        """:meth:`prepare` after the draws with blocking vehicles in the scene, its per-pair arithmetic compiled
        (:mod:`~refpts_env.comm._radio_kernels`: the same floats); the transcendental functions stay in numpy."""
        i, j = self._iu
        w = self._world
        assert w is not None
        n = i.size
        rel, h_x, h_y = np.empty((n, 2)), np.empty((2, n)), np.empty((2, n))
        # rel = pos[j] - pos[i] and its change, as the rows of one hypot's arguments (elementwise: the same values).
        kernels.pair_offsets(pos, i, j, self._rel, rel, h_x[0], h_y[0], h_x[1], h_y[1])
        dm = np.hypot(h_x, h_y)
        d, moved = dm[0], dm[1]  # (by index, as the draws' rows)
        lg = distance_log10(d)  # what los_path_loss_db and blockage_params take the logarithm of
        cond0 = self._building_cond(pos[i], pos[j]) if self._buildings_block() else np.zeros(n, np.int64)  # LOS
        rows, cos_yaw, sin_yaw = self._scene_arrays(w)
        cond, x, mq, ext = np.empty(n, np.int64), np.empty(n), np.empty((2, n)), np.empty(n, bool)
        any_ext = kernels.pair_blockage(
            pos, i, j, rows, cond0, f64(w.pos), cos_yaw, sin_yaw, f64(w.size), lg, moved, self._consts[0], cond, x,
            mq[0], mq[1], ext,
        )  # fmt: skip
        if any_ext:  # lognormal_db's exponent where some pair has the extra loss
            # log(m) and s2 = log(q) in one call, then exp of the correlation exponent and of lognormal_db's
            # exponent in one (elementwise ufuncs over the rows of one array: the same values).
            lm_s2 = np.log(mq)
            arg = np.empty((2, n))
            kernels.blockage_exponents(x, lm_s2[0], lm_s2[1], z_blk, arg)
            np.exp(arg, out=arg)
            ex, e_blk = arg[0], arg[1]
        else:
            ex = np.exp(x)
            e_blk = x  # read nowhere (no pair has the extra loss)
        z = np.empty(n)
        A = self.n
        power, sensed, p_pro = np.empty((A, A)), np.empty((A, A), bool), np.empty((A, A))
        mu_link, link_d = np.empty(2 * n), np.empty(2 * n)
        kernels.pair_power(
            i, j, ex, moved, cond, self._cond_prev, self._z, z_new, lg, ext, e_blk, self._consts[1], FER_EBNO_DB,
            FER_TABLE, d, z, power, sensed, p_pro, mu_link, link_d,
        )  # fmt: skip
        self._z, self._rel, self._cond_prev = z, rel, cond
        self.power, self.sensed, self._p_pro = power, sensed, p_pro
        use = self._use_contention()
        self._cont = self._contention_links(pos, present, d, i, j, mu_link, link_d) if use else None

    @staticmethod
    def _scene_arrays(w: WorldState) -> tuple[np.ndarray, ...]:
        """The world's agent rows and the cos and sin of its vehicles' headings for the compiled blockage test
        (which reads the boxes' centres, half sizes and heights from ``pos`` and ``size`` as the numpy path does)."""
        yaw = np.asarray(w.yaw, dtype=np.float64)
        return np.ascontiguousarray(w.agent_rows, dtype=np.int64), np.cos(yaw), np.sin(yaw)

    def _pair_conditions(self, pos: np.ndarray, i: np.ndarray, j: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, ...]:
        """Condition of each pair, and the NLOSv extra-loss parameters."""
        a0, a1 = pos[i], pos[j]
        cond = self._building_cond(a0, a1) if self._buildings_block() else np.full(i.size, LOS)
        h = np.full(self.n, self.prop.min_antenna_height_m)
        mu_a = sig_a = np.zeros(i.size)
        active = np.zeros(i.size, bool)
        w = self._world
        if w is None or self.prop.model == "winner_b1":
            return cond, mu_a, sig_a, active
        rows = w.agent_rows
        ok = rows >= 0
        h[ok] = np.maximum(w.size[rows[ok], 2], self.prop.min_antenna_height_m)
        if self.prop.vehicle_blockage and len(w):
            own = np.empty((i.size, 2), rows.dtype)  # a link's own end vehicles do not block it
            own[:, 0], own[:, 1] = rows[i], rows[j]
            hit, h_blk = segments_blocking(a0, a1, w.pos[:, :2], w.yaw, 0.5 * w.size[:, :2], own, w.size[:, 2])
            blocked = hit & (cond == LOS)
            mu_a, sig_a, active = blockage_params(d, h[i], h[j], h_blk)
            cond = np.where(blocked, NLOSV, cond)
        return cond, mu_a, sig_a, active

    def _use_contention(self) -> bool:
        return self.cfg.contention.model != "none" and self.flows.rate.size > 0

    def _contention_links(
        self,
        pos: np.ndarray,
        present: np.ndarray,
        d_pair: np.ndarray,
        i: np.ndarray,
        j: np.ndarray,
        mu_link: np.ndarray | None = None,
        link_d: np.ndarray | None = None,
    ) -> LinkContention:
        """Contention coefficients of every directed agent link against the background flows (``mu_link``,
        ``link_d``: the links' desired powers and distances if known)."""
        if self._contention is None:
            self._contention = ContentionModel(self.prop, self.cfg.capacity_bps, self.cfg.contention)
        # ``i, j`` are the pairs of ``_iu``: the directed links are the episode's.
        src, dst = self._link_src, self._link_dst
        d = np.concatenate([d_pair, d_pair]) if link_d is None else link_d
        f = self.flows
        sig = self._sigma_los
        # Every agent's paths to every flow once; links index them by sender and receiver. The frame's
        # scene computed them already when the agents have not moved since (the same values).
        paths = self._paths
        if paths is not None and _same_positions(paths[0], pos):
            dd, _, mu, sg, psr = paths[1:]
        else:
            dd, _, mu, sg, psr = self._paths_to_flows(pos)
        if mu_link is None:
            pw = self.power[src, dst]
            mu_d = np.where(np.isfinite(pw), pw, -300.0)
        else:
            mu_d = mu_link
        # (A handful of agents: the NaN test on the Python floats of the column, numpy's mask only when needed.)
        any_unseen = any(map(math.isnan, pos[:, 0].tolist()))
        if any_unseen:
            unseen = np.isnan(pos[:, 0])
            # An agent whose position was never seen has no paths (NaN rows): no packet of it or to it is ever
            # decided, so its links' coefficients are never read. They are computed on a placeholder row (a
            # seen agent's) and set to NaN; every other link reads only its own two agents' rows.
            dd, mu, sg, psr, d, mu_d = (np.array(x, dtype=np.float64) for x in (dd, mu, sg, psr, d, mu_d))
            seen = np.flatnonzero(~unseen)
            fill = int(seen[0]) if seen.size else -1
            for x in (dd, mu, sg, psr):
                x[unseen] = x[fill] if fill >= 0 else 0.0
            dead = unseen[src] | unseen[dst]
            d[dead], mu_d[dead] = 0.0, -300.0
        # The desired power is known: sigma 0 (LinkGeometry(...) of every field).
        link = frozen_record(LinkGeometry, d=d, mu=mu_d, sigma=0.0, cbr=self.cbr_bg[src])
        out = self._contention.link_losses_by_agent(
            link, src, dst, f.rate, self._flow_airtime(), sig, dd, mu, sg, psr, self.cfg.contention.max_interferer_m
        )
        if any_unseen:
            out.rxb[dead], out.fixed[dead], out.per_second[dead] = np.nan, np.nan, np.nan
        return out

    # ---------------------------------------------------------------- losses
    def loss_probability(self, src: int, dst: np.ndarray, airtime: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Losses of packets from ``src`` to the receivers ``dst``.

        Args:
            src: sender.
            dst: (R,) receivers.
            airtime: (U,) on-air durations of the packets (seconds).

        Returns:
            ``(sen, p)``: (R,) receivers that cannot sense the sender (every packet lost) and (R, U)
            probability that a sensed packet of each duration is lost (PRO, RXB, COL together). Both are
            shared between calls of one delivery: do not modify them.
        """
        airtime = np.asarray(airtime, dtype=np.float64)
        key = (int(src), np.asarray(dst).tobytes(), airtime.tobytes())
        hit = self._lp_cache.get(key)
        if hit is None:
            hit = self._lp_cache[key] = self._loss_probability(src, dst, airtime)
        return hit

    def packet_losses(self, src: np.ndarray, dst: np.ndarray, airtime: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Losses of M (sender, receiver, duration) rows at once: what :meth:`loss_probability` gives each row.

        One computation for every packet of a delivery instead of one per packet. Element for element the
        same operations as :meth:`_loss_probability` (the collision sum runs over the interferers of one
        row, as there), so the same bits.

        Args:
            src, dst: (M,) sender and receiver of each row (``src != dst``).
            airtime: (M,) the on-air duration of each row's packet, seconds.

        Returns:
            ``(sen, p)``: (M,) the receiver cannot sense the sender, and the probability that a sensed
            packet is lost.
        """
        cont = self._cont
        kernels = radio_kernels()
        if cont is not None and kernels is not None:  # the gathers and products below per row, compiled
            src, dst = np.ascontiguousarray(src, dtype=np.int64), np.ascontiguousarray(dst, dtype=np.int64)
            sen, keep, q = self._row_buffers(cont, src.shape[0])
            kernels.packet_rows(
                src, dst, f64(airtime), self.sensed, self._p_pro, self._link_index, cont.rxb, cont.fixed,
                cont.per_second, sen, keep, q,
            )  # fmt: skip
            return sen, self._row_loss(kernels, keep, q)
        sen = ~self.sensed[src, dst]
        keep = 1.0 - self._p_pro[src, dst]
        if cont is None:
            return sen, 1.0 - keep
        li = self._link_index[src, dst]
        keep = keep * (1.0 - cont.rxb[li])
        col = collision_probability_rows(cont.fixed, cont.per_second, li, np.asarray(airtime, dtype=np.float64))
        return sen, 1.0 - keep * (1.0 - col)

    @staticmethod
    def _row_buffers(cont: LinkContention, m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The compiled rows' outputs for ``m`` packet rows: not sensed, kept, and the log1p arguments (M, K)."""
        return np.empty(m, bool), np.empty(m), np.empty((m, cont.fixed.shape[1]))

    @staticmethod
    def _row_loss(kernels: ModuleType, keep: np.ndarray, q: np.ndarray) -> np.ndarray:
        """(M,) ``1 - keep (1 - col)`` with ``col = 1 - exp(sum(log1p(q), axis=1))`` (collision_probability_rows'
        ufuncs, in place: the same values; the last four operations compiled, in numpy's order). Overwrites ``q``."""
        e = exp_log1p_sum(q)
        kernels.loss_rows(keep, e)
        return e

    def _loss_probability(self, src: int, dst: np.ndarray, airtime: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cont = self._cont
        kernels = radio_kernels() if cont is not None and airtime.size == 1 else None
        if kernels is not None:
            # One duration (a burst's mean fragment): each receiver's row as packet_losses computes it (the same
            # operations per element and the same sum over a row's interferers: the same bits), compiled gathers.
            assert cont is not None
            dst = np.ascontiguousarray(dst, dtype=np.int64)
            sen, keep, q = self._row_buffers(cont, dst.shape[0])
            kernels.sender_rows(
                int(src), dst, float(airtime[0]), self.sensed, self._p_pro, self._link_index, cont.rxb, cont.fixed,
                cont.per_second, sen, keep, q,
            )  # fmt: skip
            return sen, self._row_loss(kernels, keep, q)[:, None]
        lk = (int(src), np.asarray(dst).tobytes())
        link = self._link_cache.get(lk)
        if link is None:
            sen = ~self.sensed[src, dst]
            keep = 1.0 - self._p_pro[src, dst]
            if self._cont is not None:
                li = self._link_index[src, dst]
                keep = keep * (1.0 - self._cont.rxb[li])
                link = (sen, keep, self._cont.fixed[li], self._cont.per_second[li])
            else:
                link = (sen, keep)
            self._link_cache[lk] = link
        sen, keep = link[0], link[1]
        if self._cont is not None:
            col = collision_probability(link[2], link[3], airtime)  # (R, U), as LinkContention.collision
            return sen, 1.0 - keep[:, None] * (1.0 - col)
        return sen, np.broadcast_to(1.0 - keep[:, None], (dst.size, np.size(airtime))).copy()

    def busy_ratio(self, airtime: np.ndarray, window_s: float, in_range: np.ndarray) -> np.ndarray:
        """(A,) channel busy ratio each agent measured over a window (background plus sensed agents).

        Args:
            airtime: (A,) seconds each agent transmitted in the window.
            window_s: the window length, seconds.
            in_range: (A, A) pairs within ``comm_range_m`` (used when there is no propagation model).
        """
        if window_s <= 0.0 or not math.isfinite(window_s):
            return self.cbr_bg.copy()
        kernels = radio_kernels()
        if kernels is not None and self.prop.enabled:  # the expressions below per agent, compiled
            out = np.empty(self.n)
            kernels.busy_ratio(self.sensed, in_range, f64(airtime), float(window_s), self._u_bg, CBR_CONSTS, out)
            return out
        sensed = (self.sensed & in_range) if self.prop.enabled else in_range
        np.fill_diagonal(sensed, False)
        u_agents = (sensed * (np.asarray(airtime) / window_s)[:, None]).sum(axis=0)
        return np.minimum(cbr_from_load(self._u_bg + u_agents), 1.0)

    def sensing_probability_at(self, d: np.ndarray) -> np.ndarray:
        """LOS sensing probability at distance(s) ``d`` (for tests and docs)."""
        return sensing_probability(self.prop, mean_rx_dbm(self.prop, d, LOS), self.prop.sigma(LOS))


__all__ = ["Radio"]
