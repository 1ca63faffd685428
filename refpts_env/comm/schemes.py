"""Sharing schemes that send sized payloads: what each sender puts on air, and what a delivery covers.

For ``bev_features`` every sender sends its whole BEV map (:class:`~refpts_env.fusion.config.BevConfig`),
the same tiles every frame. For ``bev_sparse`` it sends the cells its confident detections cover
(:class:`~refpts_env.fusion.config.SparseConfig`). For ``raw_points`` it sends its sensor's raw data
(:class:`~refpts_env.fusion.config.RawPointsConfig`) in polar tiles of equal point counts. A receiver
learns, from the tiles that arrived, which objects of the sender's view it has data of
(:meth:`SizedScheme.covered`); the joint detection (:mod:`refpts_env.perception.joint`) does the rest.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from refpts_env.comm.codec import Codec
from refpts_env.comm.message import LEVELS, Fields
from refpts_env.comm.payloads import (
    GridTiling,
    PolarTiling,
    SizedPayload,
    dense_payload,
    points_payload,
    select_cells,
    sparse_payload,
)
from refpts_env.config import ConfigError
from refpts_env.fusion.config import FUSION_METHODS, FusionConfig
from refpts_env.perception.config import DetectorConfig
from refpts_env.perception.detector import View
from refpts_env.types import ObjectSet, WorldState


class SizedScheme:
    """The payloads and coverage of one sized scheme for the scenario's agents.

    Args:
        fusion: the fusion configuration (method and scheme settings).
        profiles: each agent's detector profile name.
        detectors: each agent's detector configuration.
        max_payload_bytes: the channel's largest packet payload (a tile must fit one).

    Raises:
        ConfigError: a tile does not fit a packet (naming the field), or the method sends no sized payload.
    """

    def __init__(
        self, fusion: FusionConfig, profiles: Sequence[str], detectors: Sequence[DetectorConfig], max_payload_bytes: int
    ) -> None:
        method = FUSION_METHODS[fusion.method]
        if not method.sized:
            raise ConfigError(f"fusion.method {fusion.method!r} sends no sized payload")
        self.kind = method.sends
        self.fusion = fusion
        self.detectors = list(detectors)
        self.profiles = list(profiles)
        nx, ny, cell, _, _, tx, ty = fusion.bev.resolved()
        self.grid = GridTiling(nx, ny, cell, tx, ty, fusion.bev.order)
        self._selected: dict[int, np.ndarray] = {}
        if self.kind in ("bev_dense", "bev_sparse"):
            worst = fusion.bev.tile_bytes()
            if self.kind == "bev_sparse":
                worst = tx * ty * (self._sparse_cell_bytes() + fusion.sparse.index_bytes) + fusion.bev.tile_header_bytes
            if worst > max_payload_bytes:
                raise ConfigError(
                    f"fusion.bev.tile_cells: a tile takes up to {worst} B, more than a packet "
                    f"(comm.channel.max_payload_bytes = {max_payload_bytes}); use smaller tiles"
                )
            self._dense = dense_payload(self.grid, fusion.bev.cell_bytes(), fusion.bev.tile_header_bytes)
        self._polar: list[PolarTiling] = []
        self._raw: list[SizedPayload] = []
        if self.kind == "raw_points":
            hdr = fusion.raw_points.tile_header_bytes
            for prof, det in zip(self.profiles, self.detectors, strict=True):
                sensor = fusion.raw_points.sensor(prof)
                per_tile = (max_payload_bytes - hdr) // sensor.bytes_per_point
                if per_tile < 1:
                    raise ConfigError(
                        f"fusion.raw_points.sensors.{prof}.bytes_per_point ({sensor.bytes_per_point}) plus the tile "
                        f"header does not fit a packet ({max_payload_bytes} B)"
                    )
                tiling = PolarTiling.for_points(det.range_m, math.ceil(max(sensor.points_per_frame, 1) / per_tile))
                self._polar.append(tiling)
                self._raw.append(points_payload(tiling, sensor.points_per_frame, sensor.bytes_per_point, hdr))

    def _sparse_cell_bytes(self) -> int:
        _, _, _, ch, _, _, _ = self.fusion.bev.resolved()
        return ch * self.fusion.sparse.value_bytes

    # ---------------------------------------------------------------- sending
    def payload(self, sender: int, detections: ObjectSet) -> SizedPayload:
        """What ``sender`` sends this frame (its detections pick the cells of ``bev_sparse``)."""
        if self.kind == "bev_dense":
            return self._dense
        if self.kind == "raw_points":
            return self._raw[sender]
        sp = self.fusion.sparse
        sel = select_cells(self.grid, detections, sp.threshold, sp.margin_m, sp.top_fraction)
        self._selected[sender] = sel
        return sparse_payload(
            self.grid, sel, self._sparse_cell_bytes(), sp.index_bytes, self.fusion.bev.tile_header_bytes
        )

    def max_payload_bytes(self, sender: int) -> int:
        """The largest payload ``sender`` can send in a frame (content only, no tile headers)."""
        if self.kind == "bev_dense":
            return self._dense.content_bytes
        if self.kind == "raw_points":
            return self._raw[sender].content_bytes
        return self.grid.n_cells * (self._sparse_cell_bytes() + self.fusion.sparse.index_bytes)

    # ---------------------------------------------------------------- receiving
    def covered(self, sender: int, view: View, world: WorldState, delivered_tiles: np.ndarray) -> np.ndarray:
        """(K,) which objects of ``sender``'s view lie in delivered regions of its data (and, sparse, were sent)."""
        xy = _in_frame(world, sender, view.rows, self.detectors[sender].latency_s)
        if self.kind == "raw_points":
            tile = self._polar[sender].tile_of(xy)
            return (tile >= 0) & delivered_tiles[np.maximum(tile, 0)]
        cell = self.grid.cell_index(xy)
        tile = self.grid.tile_of_cell(cell)
        ok = (tile >= 0) & delivered_tiles[np.maximum(tile, 0)]
        if self.kind == "bev_sparse":
            sel = self._selected.get(sender)
            ok &= sel[np.maximum(cell, 0)] if sel is not None else False
        return ok

    def weight(self, sender: int, receiver: int) -> float:
        """How much ``sender``'s data counts in ``receiver``'s joint detection (1, 1 - domain gap or 0)."""
        if self.kind == "raw_points":
            rp = self.fusion.raw_points
            same = rp.sensor(self.profiles[sender]).modality == rp.sensor(self.profiles[receiver]).modality
            return 1.0 if same else 0.0
        same = self.detectors[sender].model_id == self.detectors[receiver].model_id
        return 1.0 if same else 1.0 - self.fusion.joint.domain_gap

    def extent(self, receiver: int) -> Callable[[np.ndarray], np.ndarray]:
        """Where the receiver's joint head detects (its true frame): within its own detector's range.

        The senders' maps (each ``fusion.bev.grid`` around its sender) or point clouds are warped into
        the ego's detection space, which is as large as its own detector's.
        """
        r2 = self.detectors[receiver].range_m ** 2
        return lambda xy: xy[:, 0] ** 2 + xy[:, 1] ** 2 <= r2


def max_payload_bytes(fusion: FusionConfig, codec: Codec, profile: str, n_objects: int = 900) -> int:
    """The largest payload one sender of ``fusion.method`` sends per frame: the paper's Table 4 arithmetic.

    Records only for the codec schemes (``n_objects`` reference points or boxes in ``codec``'s layout,
    ``fusion.queries.max_objects`` queries), the map for ``bev_features`` (every cell), every cell with
    its index for ``bev_sparse``, the raw data of ``profile``'s sensor for ``raw_points``; no packet or tile
    headers (the channel's counters have those).
    """
    m = FUSION_METHODS[fusion.method]
    if m.sends == "nothing":
        return 0
    if m.sends == "refpts":
        return n_objects * codec.bytes_per_object(LEVELS[m.shares or "pos"])
    if m.sends == "queries":
        q = fusion.queries
        return q.max_objects * codec.bytes_per_object(LEVELS[m.shares or "pos"] | Fields.QUERY, q.query_dim)
    if m.sends == "bev_dense":
        return fusion.bev.map_bytes()
    if m.sends == "bev_sparse":
        nx, ny, _, ch, _, _, _ = fusion.bev.resolved()
        return nx * ny * (ch * fusion.sparse.value_bytes + fusion.sparse.index_bytes)
    return fusion.raw_points.sensor(profile).frame_bytes()


def _in_frame(world: WorldState, agent: int, rows: np.ndarray, latency: float) -> np.ndarray:
    """(K, 2) positions of world ``rows`` as of ``latency`` ago in ``agent``'s true frame."""
    r = int(world.agent_rows[agent])
    xy = world.pos[rows, :2] - world.vel[rows] * latency - world.pos[r, :2]
    c, s = math.cos(float(world.yaw[r])), math.sin(float(world.yaw[r]))
    return np.column_stack([c * xy[:, 0] + s * xy[:, 1], -s * xy[:, 0] + c * xy[:, 1]])


__all__ = ["SizedScheme", "max_payload_bytes"]
