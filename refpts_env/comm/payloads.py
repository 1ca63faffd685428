"""Sized payloads: feature maps and point clouds as fragment sizes grouped in spatial tiles.

A feature map or a point cloud is never built: it is a vector of fragment sizes, one fragment per
spatial tile of the sender's view, each at most one packet (``max_payload_bytes``; the channel adds its
per-packet overhead on air). The channel moves all of a burst's fragments in one numpy pass; a lost or
late fragment is a lost region of that sender's view for that frame.

Tilings (sender frame: x forward, y left, the sender at the origin):

* :class:`GridTiling`: a BEV grid of ``nx x ny`` cells of ``cell_m`` metres centred on the sender,
  cut into blocks of ``tile_x x tile_y`` cells (edge blocks may be smaller).
* :class:`PolarTiling`: rings of equal width out to ``range_m`` times equal sectors. A spinning
  sensor's returns are about uniform in range and azimuth (each ring of beams hits the ground at one
  range), so each polar tile holds the same number of points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from refpts_env.types import ObjectSet

#: Transmission orders of a grid's tiles.
TileOrder = Literal["center_out", "raster"]


@dataclass(frozen=True, eq=False)
class SizedPayload:
    """One sender's payload of one frame, as fragment sizes in transmission order.

    Attributes:
        kind: what it carries (``"bev_features"``, ``"bev_sparse"``, ``"raw_points"``).
        sizes: (F,) payload bytes of each fragment (tile content + tile header), each >= 1.
        tiles: (F,) the tile each fragment carries (ids of the payload's tiling).
        content_bytes: bytes of the map or points proper (without tile headers).
        n_tiles: tiles of the tiling (sent or not).
    """

    kind: str
    sizes: np.ndarray
    tiles: np.ndarray
    content_bytes: int
    n_tiles: int

    def __post_init__(self) -> None:
        if self.sizes.shape != self.tiles.shape or self.sizes.ndim != 1:
            raise ValueError("sizes and tiles must be 1-D arrays of the same length")
        # Own read-only copies: the sums cached below (the same payload is offered every frame) stay true.
        for name in ("sizes", "tiles"):
            a = np.array(getattr(self, name))
            a.flags.writeable = False
            object.__setattr__(self, name, a)

    @property
    def n_fragments(self) -> int:
        """Fragments (packets) of the payload."""
        return int(self.sizes.shape[0])

    @property
    def total_bytes(self) -> int:
        """Payload bytes of all fragments (tile headers included, per-packet overhead not)."""
        return self._stats()[2]

    def size_range(self) -> tuple[int, int]:
        """Smallest and largest fragment, bytes (0, 0 without fragments)."""
        lo, hi, _ = self._stats()
        return lo, hi

    def prefix_bytes(self) -> np.ndarray:
        """(F + 1,) cumulative fragment sizes from 0 (computed once; read-only)."""
        hit = self.__dict__.get("_prefix")
        if hit is None:
            hit = np.concatenate([[0], np.cumsum(self.sizes)])
            hit.flags.writeable = False
            self.__dict__["_prefix"] = hit
        return hit

    def air_bytes(self, overhead_bytes: int) -> np.ndarray:
        """(F,) on-air bytes ``sizes + overhead_bytes`` of each fragment as float64 (exact: integers below 2**53),
        computed once per overhead; read-only."""
        cache = self.__dict__.setdefault("_air", {})
        hit = cache.get(overhead_bytes)
        if hit is None:
            hit = cache[overhead_bytes] = (self.sizes + overhead_bytes).astype(np.float64)
            hit.flags.writeable = False
        return hit

    def fragment_index(self) -> np.ndarray:
        """(F,) ``arange(F)`` as int64, computed once; read-only (slices of it are a burst's fragment rows)."""
        hit = self.__dict__.get("_index")
        if hit is None:
            hit = self.__dict__["_index"] = np.arange(self.n_fragments, dtype=np.int64)
            hit.flags.writeable = False
        return hit

    def min_size(self, n: int) -> int:
        """Smallest of the first ``n`` fragments (``n >= 1``), cached per ``n``."""
        cache = self.__dict__.setdefault("_min_within", {})
        hit = cache.get(n)
        if hit is None:
            hit = cache[n] = int(self.sizes[:n].min())
        return hit

    def _stats(self) -> tuple[int, int, int]:
        """(min, max, sum) of ``sizes``, computed once: the same payload is offered every frame."""
        hit = self.__dict__.get("_size_stats")
        if hit is None:
            s = self.sizes
            hit = (int(s.min()), int(s.max()), int(s.sum())) if s.size else (0, 0, 0)
            self.__dict__["_size_stats"] = hit
        return hit

    def fragments_within(self, budget_bytes: float, overhead_bytes: int) -> int:
        """How many leading fragments fit in ``budget_bytes`` on air (``overhead_bytes`` each)."""
        if not math.isfinite(budget_bytes):
            return self.n_fragments
        cache = self.__dict__.setdefault("_within", {})  # the same payload is offered every frame
        key = (float(budget_bytes), int(overhead_bytes))
        hit = cache.get(key)
        if hit is None:
            cum = np.cumsum(self.sizes + overhead_bytes)
            hit = cache[key] = int(np.searchsorted(cum, budget_bytes, side="right"))
        return hit

    def on_air_bytes(self, overhead_bytes: int) -> int:
        """Bytes on air with ``overhead_bytes`` added to every fragment."""
        return self.total_bytes + overhead_bytes * self.n_fragments

    def delivered_tiles(self, fragment_mask: np.ndarray) -> np.ndarray:
        """(n_tiles,) bool: tiles whose fragment is marked in ``fragment_mask`` (F,)."""
        out = np.zeros(self.n_tiles, bool)
        out[self.tiles[np.asarray(fragment_mask, dtype=bool)]] = True
        return out


def fragment_count(total_bytes: int, max_payload_bytes: int) -> int:
    """Fragments needed for ``total_bytes`` in packets of at most ``max_payload_bytes``."""
    return math.ceil(total_bytes / max_payload_bytes) if total_bytes > 0 else 0


@dataclass(frozen=True)
class GridTiling:
    """A BEV grid centred on the sender, cut into rectangular tiles.

    Attributes:
        nx, ny: cells along x (forward) and y (left).
        cell_m: cell size, metres.
        tile_x, tile_y: cells per tile along x and y.
        order: ``"center_out"`` (tiles nearest the sender first, ties by index) or ``"raster"``.
    """

    nx: int
    ny: int
    cell_m: float
    tile_x: int = 1
    tile_y: int = 1
    order: TileOrder = "center_out"

    @property
    def ntx(self) -> int:
        """Tiles along x."""
        return -(-self.nx // self.tile_x)

    @property
    def nty(self) -> int:
        """Tiles along y."""
        return -(-self.ny // self.tile_y)

    @property
    def n_tiles(self) -> int:
        """Tiles in the grid."""
        return self.ntx * self.nty

    @property
    def n_cells(self) -> int:
        """Cells in the grid."""
        return self.nx * self.ny

    @property
    def half_extent(self) -> tuple[float, float]:
        """Half the grid's size along x and y, metres."""
        return 0.5 * self.nx * self.cell_m, 0.5 * self.ny * self.cell_m

    def cell_index(self, xy: np.ndarray) -> np.ndarray:
        """(N,) flat cell index (``ix * ny + iy``) of sender-frame points, -1 outside the grid."""
        hx, hy = self.half_extent
        ix = np.floor((xy[:, 0] + hx) / self.cell_m).astype(np.int64)
        iy = np.floor((xy[:, 1] + hy) / self.cell_m).astype(np.int64)
        ok = (ix >= 0) & (ix < self.nx) & (iy >= 0) & (iy < self.ny)
        return np.where(ok, ix * self.ny + iy, -1)

    def tile_of_cell(self, cell: np.ndarray) -> np.ndarray:
        """Tile id of flat cell indices (-1 stays -1)."""
        cell = np.asarray(cell)
        ix, iy = cell // self.ny, cell % self.ny
        return np.where(cell >= 0, (ix // self.tile_x) * self.nty + iy // self.tile_y, -1)

    def tile_of(self, xy: np.ndarray) -> np.ndarray:
        """(N,) tile id of sender-frame points, -1 outside the grid."""
        return self.tile_of_cell(self.cell_index(xy))

    def cells_per_tile(self) -> np.ndarray:
        """(n_tiles,) cells in each tile (edge tiles may hold fewer)."""
        wx = np.minimum(self.tile_x, self.nx - np.arange(self.ntx) * self.tile_x)
        wy = np.minimum(self.tile_y, self.ny - np.arange(self.nty) * self.tile_y)
        return (wx[:, None] * wy[None, :]).reshape(-1)

    def tile_centres(self) -> np.ndarray:
        """(n_tiles, 2) tile centres in the sender frame."""
        hx, hy = self.half_extent
        x0 = np.arange(self.ntx) * self.tile_x * self.cell_m - hx
        y0 = np.arange(self.nty) * self.tile_y * self.cell_m - hy
        x1 = np.minimum(x0 + self.tile_x * self.cell_m, hx)
        y1 = np.minimum(y0 + self.tile_y * self.cell_m, hy)
        cx, cy = np.meshgrid(0.5 * (x0 + x1), 0.5 * (y0 + y1), indexing="ij")
        return np.column_stack([cx.reshape(-1), cy.reshape(-1)])

    def transmission_order(self) -> np.ndarray:
        """Tile ids in the order they are sent."""
        ids = np.arange(self.n_tiles)
        if self.order == "raster":
            return ids
        c = self.tile_centres()
        return np.lexsort((ids, np.round(np.hypot(c[:, 0], c[:, 1]), 9)))


@dataclass(frozen=True)
class PolarTiling:
    """Rings times sectors around the sender, out to ``range_m``.

    Attributes:
        range_m: outer radius, metres.
        n_rings: rings of equal width.
        n_sectors: sectors of equal angle (the first starts at -pi).
    """

    range_m: float
    n_rings: int
    n_sectors: int

    @property
    def n_tiles(self) -> int:
        """Tiles (rings x sectors)."""
        return self.n_rings * self.n_sectors

    def tile_of(self, xy: np.ndarray) -> np.ndarray:
        """(N,) tile id (``ring * n_sectors + sector``) of sender-frame points, -1 beyond ``range_m``."""
        r = np.hypot(xy[:, 0], xy[:, 1])
        ring = np.minimum((r / self.range_m * self.n_rings).astype(np.int64), self.n_rings - 1)
        th = np.arctan2(xy[:, 1], xy[:, 0])
        sec = np.minimum(((th + math.pi) / (2 * math.pi) * self.n_sectors).astype(np.int64), self.n_sectors - 1)
        return np.where(r <= self.range_m, ring * self.n_sectors + sec, -1)

    @staticmethod
    def for_points(range_m: float, n_tiles_min: int) -> PolarTiling:
        """A tiling with at least ``n_tiles_min`` tiles, about four times as many sectors as rings."""
        n_r = max(1, math.ceil(math.sqrt(max(n_tiles_min, 1) / 4.0)))
        n_s = max(1, math.ceil(n_tiles_min / n_r))
        return PolarTiling(range_m, n_r, n_s)


# --------------------------------------------------------------------------------------- builders


def dense_payload(
    tiling: GridTiling, cell_bytes: int, tile_header_bytes: int, kind: str = "bev_features"
) -> SizedPayload:
    """A dense map: every tile, ``cells x cell_bytes + tile_header_bytes`` each, in transmission order."""
    order = tiling.transmission_order()
    content = tiling.cells_per_tile() * cell_bytes
    return SizedPayload(
        kind,
        (content + tile_header_bytes)[order].astype(np.int64),
        order.astype(np.int64),
        int(content.sum()),
        tiling.n_tiles,
    )


def sparse_payload(
    tiling: GridTiling, selected: np.ndarray, cell_bytes: int, index_bytes: int, tile_header_bytes: int
) -> SizedPayload:
    """Only the selected cells: each costs ``cell_bytes + index_bytes``; tiles without one are not sent.

    Args:
        tiling: the map's grid.
        selected: (n_cells,) bool, the cells to send.
        cell_bytes: feature bytes per cell.
        index_bytes: bytes naming each sent cell inside its tile.
        tile_header_bytes: per fragment.
    """
    n_sel = np.bincount(tiling.tile_of_cell(np.flatnonzero(selected)), minlength=tiling.n_tiles)
    order = tiling.transmission_order()
    order = order[n_sel[order] > 0]
    content = n_sel * (cell_bytes + index_bytes)
    return SizedPayload(
        "bev_sparse",
        (content[order] + tile_header_bytes).astype(np.int64),
        order.astype(np.int64),
        int(content.sum()),
        tiling.n_tiles,
    )


def points_payload(tiling: PolarTiling, n_points: int, bytes_per_point: int, tile_header_bytes: int) -> SizedPayload:
    """A point cloud spread evenly over the polar tiles (the first tiles take one point more)."""
    base, extra = divmod(int(n_points), tiling.n_tiles)
    pts = np.full(tiling.n_tiles, base, np.int64)
    pts[:extra] += 1
    ids = np.flatnonzero(pts > 0)
    content = pts[ids] * bytes_per_point
    return SizedPayload(
        "raw_points", content + tile_header_bytes, ids.astype(np.int64), int(content.sum()), tiling.n_tiles
    )


def select_cells(
    tiling: GridTiling, objects: ObjectSet, threshold: float, margin_m: float, top_fraction: float = 0.0
) -> np.ndarray:
    """Where2comm-like selection: the cells a confident detection covers (its box grown by ``margin_m``).

    A cell's confidence is the highest score of the boxes covering its centre. With ``top_fraction > 0``
    the most confident ``top_fraction`` of all cells are kept (among those with any confidence) instead
    of those at or above ``threshold``.

    Returns:
        (n_cells,) bool.
    """
    conf = np.zeros(tiling.n_cells)
    n = len(objects)
    if n:
        hl = 0.5 * objects.size[:, 0] + margin_m
        hw = 0.5 * objects.size[:, 1] + margin_m
        r = np.hypot(hl, hw)
        k = int(np.ceil(2.0 * r.max() / tiling.cell_m)) + 1
        off = (np.arange(k) - k // 2) * tiling.cell_m
        ox, oy = np.meshgrid(off, off, indexing="ij")
        hx, hy = tiling.half_extent
        # Cell centres near each box: snap the box centre to the grid, add the window offsets.
        cx = (np.floor((objects.pos[:, 0] + hx) / tiling.cell_m) + 0.5) * tiling.cell_m - hx
        cy = (np.floor((objects.pos[:, 1] + hy) / tiling.cell_m) + 0.5) * tiling.cell_m - hy
        px = cx[:, None] + ox.reshape(1, -1)
        py = cy[:, None] + oy.reshape(1, -1)
        dx, dy = px - objects.pos[:, 0:1], py - objects.pos[:, 1:2]
        c, s = np.cos(objects.yaw)[:, None], np.sin(objects.yaw)[:, None]
        inside = (np.abs(c * dx + s * dy) <= hl[:, None]) & (np.abs(-s * dx + c * dy) <= hw[:, None])
        cell = tiling.cell_index(np.column_stack([px.reshape(-1), py.reshape(-1)])).reshape(px.shape)
        ok = inside & (cell >= 0)
        np.maximum.at(conf, cell[ok], np.broadcast_to(objects.score[:, None], ok.shape)[ok])
    if top_fraction > 0.0:
        k_keep = math.ceil(top_fraction * tiling.n_cells)
        cand = np.flatnonzero(conf > 0.0)
        keep = cand[np.argsort(-conf[cand], kind="stable")[:k_keep]]
        out = np.zeros(tiling.n_cells, bool)
        out[keep] = True
        return out
    return conf >= max(threshold, np.finfo(float).tiny)


__all__ = [
    "GridTiling",
    "PolarTiling",
    "SizedPayload",
    "TileOrder",
    "dense_payload",
    "fragment_count",
    "points_payload",
    "select_cells",
]
