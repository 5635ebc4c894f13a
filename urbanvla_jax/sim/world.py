"""Procedural sidewalk city: semantic raster, static objects, routes and tasks.

A world is a street grid of 2-6 blocks inside a ring road, bordered by an outer
frame of sidewalk and buildings. Roads have 3.5 m lanes with painted markings,
crosswalks cross every junction arm, and each sidewalk band has a near-road
zone (trees, poles, hydrants), a main walking zone and a far zone (benches,
planters, bins). Everything a jitted step needs is a fixed-size array in
:class:`World`; numpy-side extras (routing graph, crosswalk rectangles) live in
:class:`WorldInfo`.

Frames: world ENU metres, x east, y north. Raster cell ``(i, j)`` covers
``x in [origin[0] + j*res, +res)`` and ``y in [origin[1] + i*res, +res)``.
"""
from __future__ import annotations

import dataclasses
import enum
import math

import cv2
import flax.struct
import numpy as np
import scipy.ndimage
import scipy.sparse
import scipy.sparse.csgraph

Array = np.ndarray


class Semantic(enum.IntEnum):
    """Raster classes of the semantic map."""

    ROAD = 0
    SIDEWALK = 1
    CROSSWALK = 2
    GRASS = 3
    BUILDING = 4
    LANE_MARKING = 5


class Zone(enum.IntEnum):
    """Sidewalk zones, from the kerb to the façade."""

    NONE = 0
    NEAR_ROAD = 1
    MAIN = 2
    FAR = 3


OBJECT_CATEGORIES = ("tree", "pole", "hydrant", "bench", "planter", "bin", "cone", "bollard",
                     "sign", "bike_rack")
SPLITS = ("train", "test", "unseen")
SCENARIOS = ("c_turn",)
LANE_WIDTH_M = 3.5
CYLINDER, BOX = 0, 1

# Seeds of split s live in [offset, offset + _SPLIT_SEED_SPAN): disjoint by construction.
_SPLIT_SEED_SPAN = 10_000_000
_SPLIT_SEED_OFFSET = {"train": 0, "test": _SPLIT_SEED_SPAN, "unseen": 2 * _SPLIT_SEED_SPAN}
_C_TURN_SEED = 3 * _SPLIT_SEED_SPAN      # façade colours and texture of the c_turn scenario


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    """Shape and size of one static-object category (metres)."""

    shape: int                     # CYLINDER or BOX
    size: tuple[float, float]      # cylinder (r, r); box half extents (along, across street)
    height: tuple[float, float]    # sampled uniformly


OBJECT_SPECS: dict[str, ObjectSpec] = {
    "tree": ObjectSpec(CYLINDER, (0.3, 0.3), (5.0, 8.0)),
    "pole": ObjectSpec(CYLINDER, (0.1, 0.1), (4.5, 7.0)),
    "hydrant": ObjectSpec(CYLINDER, (0.18, 0.18), (0.7, 0.8)),
    "bench": ObjectSpec(BOX, (0.9, 0.3), (0.8, 0.9)),
    "planter": ObjectSpec(BOX, (0.6, 0.45), (0.6, 0.8)),
    "bin": ObjectSpec(CYLINDER, (0.3, 0.3), (0.9, 1.1)),
    "cone": ObjectSpec(CYLINDER, (0.2, 0.2), (0.6, 0.75)),
    "bollard": ObjectSpec(CYLINDER, (0.12, 0.12), (0.85, 1.0)),
    "sign": ObjectSpec(CYLINDER, (0.08, 0.08), (2.4, 2.8)),
    "bike_rack": ObjectSpec(BOX, (1.0, 0.15), (0.8, 0.9)),
}


@dataclasses.dataclass(frozen=True)
class SidewalkType:
    """One kind of sidewalk band: zone widths (metres), surfaces and object mix per zone."""

    name: str
    width_m: tuple[float, float]
    near_m: tuple[float, float]
    far_m: tuple[float, float]
    near_surface: Semantic
    setback_m: tuple[float, float]           # grass front yard between band and façade
    pavement_rgb: tuple[int, int, int]
    tile_m: float
    zone_share: tuple[float, float, float]   # fraction of objects in (near, main, far)
    near_objects: tuple[tuple[str, float], ...]
    main_objects: tuple[tuple[str, float], ...]
    far_objects: tuple[tuple[str, float], ...]


SIDEWALK_TYPES: dict[str, SidewalkType] = {
    "narrow": SidewalkType(
        "narrow", (2.0, 3.5), (0.6, 0.8), (0.0, 0.0), Semantic.SIDEWALK, (0.0, 0.0),
        (168, 166, 160), 1.0, (1.0, 0.0, 0.0),
        (("pole", 0.35), ("hydrant", 0.2), ("sign", 0.25), ("bollard", 0.1), ("cone", 0.1)),
        (), ()),
    "residential": SidewalkType(
        "residential", (4.0, 6.0), (1.2, 1.8), (0.6, 1.0), Semantic.GRASS, (1.0, 3.0),
        (186, 181, 171), 1.5, (0.7, 0.0, 0.3),
        (("tree", 0.6), ("pole", 0.15), ("hydrant", 0.15), ("sign", 0.1)),
        (), (("bin", 0.6), ("planter", 0.4))),
    "boulevard": SidewalkType(
        "boulevard", (6.0, 9.0), (1.5, 2.2), (1.2, 2.0), Semantic.SIDEWALK, (0.0, 0.0),
        (192, 176, 150), 2.0, (0.55, 0.0, 0.45),
        (("tree", 0.5), ("bollard", 0.2), ("sign", 0.15), ("pole", 0.15)),
        (), (("bench", 0.35), ("planter", 0.35), ("bin", 0.2), ("bike_rack", 0.1))),
    # Held out for the `unseen` split: wide commercial sidewalks with objects in the main zone.
    "commercial_wide": SidewalkType(
        "commercial_wide", (9.0, 12.0), (1.5, 2.0), (1.0, 1.5), Semantic.SIDEWALK, (0.0, 0.0),
        (204, 198, 188), 1.0, (0.3, 0.5, 0.2),
        (("tree", 0.4), ("pole", 0.2), ("sign", 0.2), ("bollard", 0.2)),
        (("bench", 0.25), ("planter", 0.25), ("bin", 0.15), ("cone", 0.2), ("bike_rack", 0.15)),
        (("planter", 0.6), ("bin", 0.4))),
}
SPLIT_SIDEWALK_TYPES = {
    "train": ("narrow", "residential", "boulevard"),
    "test": ("narrow", "residential", "boulevard"),
    "unseen": ("commercial_wide",),
}

FACADE_PALETTE = np.array(
    [(150, 72, 52), (201, 181, 142), (140, 140, 146), (221, 215, 204), (229, 209, 160),
     (112, 131, 152), (121, 92, 71), (209, 141, 112), (151, 171, 141), (86, 84, 94),
     (178, 110, 86), (190, 196, 200)], np.int32)
ROAD_RGB = (62, 62, 66)
GRASS_RGB = (72, 128, 60)
CROSSWALK_RGB = (232, 232, 226)
CENTRE_LINE_RGB = (222, 188, 48)
LANE_LINE_RGB = (228, 228, 228)
# Palette used when a World carries no baked ground colours (index = Semantic).
SEMANTIC_RGB = np.array([ROAD_RGB, (180, 176, 166), CROSSWALK_RGB, GRASS_RGB, (160, 150, 140),
                         LANE_LINE_RGB], np.uint8)


@dataclasses.dataclass(frozen=True)
class WorldConfig:
    """Raster shape and capacities; the same config gives arrays of the same shape."""

    raster_shape: tuple[int, int] = (640, 640)   # (Hr rows <-> y, Wr cols <-> x)
    resolution_m: float = 0.25
    max_objects: int = 512
    object_density: float = 0.03                 # objects per m^2 of sidewalk band
    min_block_m: float = 24.0
    route_cell_m: float = 1.0                    # coarse routing grid
    edge_penalty: float = 3.0                    # centreline bias of routes
    edge_scale_m: float = 1.0

    def __post_init__(self):
        hr, wr = self.raster_shape
        factor = self.route_cell_m / self.resolution_m
        if abs(factor - round(factor)) > 1e-6 or factor < 1:
            raise ValueError(f"route_cell_m must be a multiple of resolution_m, got "
                             f"{self.route_cell_m} and {self.resolution_m}")
        if hr % round(factor) or wr % round(factor):
            raise ValueError(f"raster_shape must be divisible by {round(factor)} "
                             f"(route_cell_m / resolution_m), got {self.raster_shape}")
        if min(hr, wr) * self.resolution_m < 64.0:
            raise ValueError(f"raster_shape * resolution_m must be >= 64 m per side, got "
                             f"{self.raster_shape} * {self.resolution_m}")
        if self.max_objects < 1:
            raise ValueError(f"max_objects must be >= 1, got {self.max_objects}")

    @property
    def route_factor(self) -> int:
        return round(self.route_cell_m / self.resolution_m)


@flax.struct.dataclass
class World:
    """Fixed-size world arrays; batch with ``jax.tree.map(np.stack, *worlds)``.

    semantic (Hr, Wr) uint8 Semantic; zone (Hr, Wr) uint8 Zone; facade_color (Hr, Wr, 3) uint8
    (0 off buildings); origin (2,) float32 m; resolution () float32 m/cell; object_xy (K, 2)
    float32 m; object_size (K, 2) float32 (cylinder (r, r), box half extents (x, y));
    object_height (K,) float32 m; object_shape (K,) int32; object_category (K,) int32;
    object_valid (K,) bool; ground_rgb (Hr, Wr) uint32 baked ground albedo (stripes, tiles,
    texture) packed as r | g << 8 | b << 16 (``pack_rgb``/``unpack_rgb``), or None, in which
    case renderers colour the ground by ``SEMANTIC_RGB``.
    """

    semantic: Array
    zone: Array
    facade_color: Array
    origin: Array
    resolution: Array
    object_xy: Array
    object_size: Array
    object_height: Array
    object_shape: Array
    object_category: Array
    object_valid: Array
    ground_rgb: Array | None = None


@dataclasses.dataclass
class WorldInfo:
    """Numpy-side extras of a world (not batched, not jitted).

    walkable (Hr, Wr) bool paved walkable cells (sidewalk + crosswalk); route_walkable
    (Hc, Wc) bool and route_cost (Hc, Wc) float32 per-metre cost on the coarse grid;
    crosswalks (n, 4) float32 rectangles (x0, y0, x1, y1) m; junctions (n, 3) float32
    (x, y, number of arms); sidewalk_area_m2 area of sidewalk bands (zone > 0); graph and
    length_graph: coarse 8-connected grids weighted by biased cost and by plain length (m).
    """

    name: str
    seed: int
    split: str
    config: WorldConfig
    walkable: Array
    route_walkable: Array
    route_cost: Array
    route_clearance: Array
    crosswalks: Array
    junctions: Array
    sidewalk_types: tuple[str, ...]
    sidewalk_area_m2: float
    graph: scipy.sparse.csr_matrix = dataclasses.field(repr=False, default=None)
    length_graph: scipy.sparse.csr_matrix = dataclasses.field(repr=False, default=None)


def split_seed(seed: int, split: str) -> int:
    """Maps a user seed into the split's own, disjoint seed range."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if not 0 <= int(seed) < _SPLIT_SEED_SPAN:
        raise ValueError(f"seed must be in [0, {_SPLIT_SEED_SPAN}), got {seed}")
    return _SPLIT_SEED_OFFSET[split] + int(seed)


# ---------------------------------------------------------------------------------------------
# Layout


@dataclasses.dataclass(frozen=True)
class _Band:
    """A sidewalk band: the rectangle it lines (inside or outside) and its zone widths."""

    rect: tuple[float, float, float, float]   # x0, y0, x1, y1 of the road edge it lines
    outside: bool                             # True: the outer frame (band outside the rect)
    kind: SidewalkType
    width: float
    near: float
    far: float
    setback: float


def _sample_band(rng, kind: SidewalkType, max_width: float, rect, outside) -> _Band:
    width = min(rng.uniform(*kind.width_m), max_width)
    near = min(rng.uniform(*kind.near_m), 0.3 * width)
    far = min(rng.uniform(*kind.far_m), 0.25 * width)
    setback = rng.uniform(*kind.setback_m)
    return _Band(rect, outside, kind, width, near, far, setback)


def _split_lengths(rng, total: float, n: int, jitter: float = 0.15) -> np.ndarray:
    weights = 1.0 + rng.uniform(-jitter, jitter, n)
    return total * weights / weights.sum()


def _cell_centres(config: WorldConfig):
    hr, wr = config.raster_shape
    res = config.resolution_m
    xs = (np.arange(wr, dtype=np.float32) + 0.5) * res
    ys = (np.arange(hr, dtype=np.float32) + 0.5) * res
    return xs[None, :], ys[:, None]


def _band_distance(band: _Band, xs, ys):
    """Chebyshev distance (m) from the band's road edge, and whether the street runs along y."""
    x0, y0, x1, y1 = band.rect
    if band.outside:
        dx = np.maximum(np.maximum(x0 - xs, xs - x1), 0.0)
        dy = np.maximum(np.maximum(y0 - ys, ys - y1), 0.0)
        dist = np.maximum(dx, dy)
        along_y = dx >= dy
        inside = dist > 0.0
    else:
        dx = np.minimum(xs - x0, x1 - xs)
        dy = np.minimum(ys - y0, y1 - ys)
        dist = np.minimum(dx, dy)
        along_y = dx <= dy
        inside = dist > 0.0
    return np.where(inside, dist, np.inf).astype(np.float32), np.broadcast_to(along_y, dist.shape)


class _Canvas:
    """Mutable numpy rasters while a world is being painted."""

    def __init__(self, config: WorldConfig):
        hr, wr = config.raster_shape
        self.config = config
        self.semantic = np.full((hr, wr), Semantic.BUILDING, np.uint8)
        self.zone = np.zeros((hr, wr), np.uint8)
        self.ground = np.zeros((hr, wr, 3), np.float32)
        self.facade = np.zeros((hr, wr, 3), np.uint8)
        self.pavement = np.zeros((hr, wr, 3), np.float32)
        self.xs, self.ys = _cell_centres(config)

    def rect_mask(self, x0, y0, x1, y1):
        return ((self.xs >= x0) & (self.xs < x1)) & ((self.ys >= y0) & (self.ys < y1))

    def paint(self, mask, semantic, rgb, zone=Zone.NONE):
        self.semantic[mask] = semantic
        self.zone[mask] = zone
        self.ground[mask] = rgb


def _paint_lots(canvas: _Canvas, rng, extent, lot_m=(8.0, 20.0), grass_fraction=0.08):
    """Fills building cells with per-lot façade colours; a few lots become lawns."""
    lx, ly = extent

    def cuts(length):
        edges = [0.0]
        while edges[-1] < length:
            edges.append(edges[-1] + rng.uniform(*lot_m))
        return np.array(edges[1:-1], np.float32)

    col = np.searchsorted(cuts(lx), canvas.xs[0], side="right")
    row = np.searchsorted(cuts(ly), canvas.ys[:, 0], side="right")
    n_cols, n_rows = col.max() + 1, row.max() + 1
    colours = FACADE_PALETTE[rng.integers(0, len(FACADE_PALETTE), (n_rows, n_cols))]
    colours = np.clip(colours + rng.integers(-14, 15, (n_rows, n_cols, 3)), 0, 255)
    lawn = rng.random((n_rows, n_cols)) < grass_fraction
    lot_rgb = colours[row[:, None], col[None, :]].astype(np.uint8)
    building = canvas.semantic == Semantic.BUILDING
    lawn_cells = building & lawn[row[:, None], col[None, :]]
    canvas.paint(lawn_cells, Semantic.GRASS, GRASS_RGB)
    building &= ~lawn_cells
    canvas.facade[building] = lot_rgb[building]
    canvas.ground[building] = lot_rgb[building]


def _paint_band(canvas: _Canvas, band: _Band):
    """Paints one sidewalk band's zones and its grass setback; returns (dist, along_y)."""
    dist, along_y = _band_distance(band, canvas.xs, canvas.ys)
    free = canvas.semantic == Semantic.BUILDING
    w, near, far = band.width, band.near, band.far
    kind = band.kind
    pave = np.array(kind.pavement_rgb, np.float32)
    canvas.paint(free & (dist < near), kind.near_surface,
                 GRASS_RGB if kind.near_surface == Semantic.GRASS else pave * 0.93, Zone.NEAR_ROAD)
    canvas.paint(free & (dist >= near) & (dist < w - far), Semantic.SIDEWALK, pave, Zone.MAIN)
    canvas.paint(free & (dist >= w - far) & (dist < w), Semantic.SIDEWALK, pave * 0.96, Zone.FAR)
    canvas.paint(free & (dist >= w) & (dist < w + band.setback), Semantic.GRASS, GRASS_RGB)
    canvas.pavement[free & (dist < w)] = pave
    return dist, along_y


def _road_layout(rng, config: WorldConfig, kinds: tuple[str, ...]):
    """Chooses grid size, road widths and positions; returns the layout as plain data."""
    lx = config.raster_shape[1] * config.resolution_m
    ly = config.raster_shape[0] * config.resolution_m
    frame_kind = SIDEWALK_TYPES[kinds[rng.integers(len(kinds))]]
    # Small rasters get a thinner outer frame so that two blocks still fit.
    frame_width = min(rng.uniform(*frame_kind.width_m), 0.08 * min(lx, ly))
    border = rng.uniform(3.0, 6.0)
    margin = border + frame_width
    grids = [(1, 2), (2, 1), (2, 2), (1, 3), (3, 1), (2, 3), (3, 2)]
    feasible = []
    for nbx, nby in grids:
        free_x = lx - 2 * margin - (nbx + 1) * 2 * LANE_WIDTH_M
        free_y = ly - 2 * margin - (nby + 1) * 2 * LANE_WIDTH_M
        if free_x / nbx >= config.min_block_m and free_y / nby >= config.min_block_m:
            feasible.append((nbx, nby))
    if not feasible:
        raise ValueError(f"raster_shape {config.raster_shape} at {config.resolution_m} m is too "
                         f"small for a 2-block grid with min_block_m={config.min_block_m}")
    nbx, nby = feasible[rng.integers(len(feasible))]

    def axis(length, nb):
        lanes = np.where(rng.random(nb + 1) < 0.3, 4, 2)
        widths = lanes * LANE_WIDTH_M
        free = length - 2 * margin - widths.sum()
        if free / nb < config.min_block_m:
            lanes[:], widths = 2, np.full(nb + 1, 2 * LANE_WIDTH_M)
            free = length - 2 * margin - widths.sum()
        blocks = _split_lengths(rng, free, nb)
        centres, pos = [], margin
        for k in range(nb + 1):
            centres.append(pos + widths[k] / 2)
            pos += widths[k] + (blocks[k] if k < nb else 0.0)
        return np.array(centres), widths, lanes

    return dict(nbx=nbx, nby=nby, x=axis(lx, nbx), y=axis(ly, nby), frame_kind=frame_kind,
                frame_width=frame_width, extent=(lx, ly))


def _paint_roads(canvas: _Canvas, layout, rng):
    """Roads, junction boxes, crosswalks and lane markings; returns crosswalks and junctions."""
    (xc, xw, xl), (yc, yw, yl) = layout["x"], layout["y"]
    x_lo, x_hi = xc[0] - xw[0] / 2, xc[-1] + xw[-1] / 2
    y_lo, y_hi = yc[0] - yw[0] / 2, yc[-1] + yw[-1] / 2
    road = np.zeros(canvas.semantic.shape, bool)
    for c, w in zip(xc, xw):
        road |= canvas.rect_mask(c - w / 2, y_lo, c + w / 2, y_hi)
    for c, w in zip(yc, yw):
        road |= canvas.rect_mask(x_lo, c - w / 2, x_hi, c + w / 2)
    canvas.paint(road, Semantic.ROAD, ROAD_RGB)

    res = canvas.config.resolution_m
    nbx, nby = layout["nbx"], layout["nby"]
    boxes = [(xc[k] - xw[k] / 2, yc[m] - yw[m] / 2, xc[k] + xw[k] / 2, yc[m] + yw[m] / 2)
             for k in range(nbx + 1) for m in range(nby + 1)]
    junctions, crosswalks, no_paint = [], [], np.zeros_like(road)
    for k in range(nbx + 1):
        for m in range(nby + 1):
            jx0, jy0, jx1, jy1 = boxes[k * (nby + 1) + m]
            no_paint |= canvas.rect_mask(jx0, jy0, jx1, jy1)
            arms = {"left": k > 0, "right": k < nbx, "down": m > 0, "up": m < nby}
            junctions.append((xc[k], yc[m], sum(arms.values())))
            setback, width = 1.0, rng.uniform(3.0, 4.0)
            for arm, present in arms.items():
                if not present:
                    continue
                if arm in ("up", "down"):       # crosses the vertical road: walk along x
                    y0 = jy1 + setback if arm == "up" else jy0 - setback - width
                    rect, stripe_axis = (jx0, y0, jx1, y0 + width), 1
                else:                           # crosses the horizontal road: walk along y
                    x0 = jx1 + setback if arm == "right" else jx0 - setback - width
                    rect, stripe_axis = (x0, jy0, x0 + width, jy1), 0
                crosswalks.append(rect)
                mask = canvas.rect_mask(*rect)
                no_paint |= canvas.rect_mask(rect[0] - 1.5, rect[1] - 1.5, rect[2] + 1.5,
                                             rect[3] + 1.5)
                # Continental stripes: 0.5 m bars along the traffic direction, alternating
                # along the walking direction.
                walk = canvas.xs if stripe_axis == 1 else canvas.ys
                bar = (np.floor(walk / 0.5).astype(np.int64) % 2 == 0)
                colour = np.where(bar[..., None], np.float32(CROSSWALK_RGB),
                                  np.float32(ROAD_RGB))
                colour = np.broadcast_to(colour, canvas.ground.shape)
                canvas.semantic[mask] = Semantic.CROSSWALK
                canvas.ground[mask] = colour[mask]

    def markings(centre, width, lanes, along_x):
        coord = canvas.xs if along_x else canvas.ys
        across = canvas.ys if along_x else canvas.xs
        offsets = [(0.0, CENTRE_LINE_RGB, False)]
        if lanes == 4:
            offsets += [(-LANE_WIDTH_M, LANE_LINE_RGB, True), (LANE_WIDTH_M, LANE_LINE_RGB, True)]
        for off, rgb, dashed in offsets:
            line = np.abs(across - (centre + off)) < res * 0.5
            if dashed:
                line = line & (np.mod(coord, 9.0) < 3.0)
            line = np.broadcast_to(line, road.shape) & road & ~no_paint
            canvas.paint(line, Semantic.LANE_MARKING, rgb)

    for c, w, n in zip(xc, xw, xl):
        markings(c, w, n, along_x=False)
    for c, w, n in zip(yc, yw, yl):
        markings(c, w, n, along_x=True)
    return (np.array(crosswalks, np.float32).reshape(-1, 4),
            np.array(junctions, np.float32).reshape(-1, 3))


def _object_pose(rng, name, along_y, at_xy):
    spec = OBJECT_SPECS[name]
    height = rng.uniform(*spec.height)
    if spec.shape == CYLINDER:
        size = (spec.size[0], spec.size[0])
    else:
        scale = rng.uniform(0.85, 1.15)
        along, across = spec.size[0] * scale, spec.size[1]
        size = (across, along) if along_y else (along, across)
    return np.array(at_xy, np.float32), np.array(size, np.float32), np.float32(height)


def _place_objects(canvas: _Canvas, rng, bands, band_fields, forbidden, max_objects):
    """Samples static objects per zone at ``object_density``; greedy spacing (>= 0.8 m gaps)."""
    res = canvas.config.resolution_m
    placed_xy, placed_size, placed_h, placed_cat, placed_shape = [], [], [], [], []
    placed_r = []
    for band, (dist, along_y) in zip(bands, band_fields):
        in_band = (canvas.zone > 0) & (dist < band.width)
        area = in_band.sum() * res * res
        quota = rng.poisson(canvas.config.object_density * area)
        kind = band.kind
        zones = [(band.near / 2, kind.near_objects, kind.zone_share[0], False),
                 (None, kind.main_objects, kind.zone_share[1], True),
                 (band.width - band.far / 2, kind.far_objects, kind.zone_share[2], False)]
        for zone_index, (line_d, mix, share, scatter) in enumerate(zones, start=1):
            count = int(round(quota * share))
            if count == 0 or not mix:
                continue
            if scatter:
                lo, hi = band.near + 0.8, band.width - band.far - 0.8
                cand = in_band & (dist >= lo) & (dist < hi)
            else:
                cand = in_band & (np.abs(dist - line_d) < res * 0.51)
            cand &= ~forbidden & (canvas.zone == zone_index)
            rows, cols = np.nonzero(cand)
            if len(rows) == 0:
                continue
            names = [n for n, _ in mix]
            weights = np.array([p for _, p in mix])
            order = rng.permutation(len(rows))[: 8 * count]
            picks = rng.choice(len(names), size=len(order), p=weights / weights.sum())
            got = 0
            for idx, pick in zip(order, picks):
                if got >= count or len(placed_xy) >= max_objects:
                    break
                i, j = rows[idx], cols[idx]
                xy = (canvas.xs[0, j], canvas.ys[i, 0])
                xy_, size, height = _object_pose(rng, names[pick], bool(along_y[i, j]), xy)
                radius = float(np.hypot(*size)) if OBJECT_SPECS[names[pick]].shape == BOX \
                    else float(size[0])
                if placed_xy:
                    gaps = np.hypot(*(np.array(placed_xy) - xy_).T) - np.array(placed_r) - radius
                    if gaps.min() < 0.8:
                        continue
                placed_xy.append(xy_)
                placed_size.append(size)
                placed_h.append(height)
                placed_cat.append(OBJECT_CATEGORIES.index(names[pick]))
                placed_shape.append(OBJECT_SPECS[names[pick]].shape)
                placed_r.append(radius)
                got += 1
    n = len(placed_xy)
    k = max_objects
    out = dict(
        object_xy=np.zeros((k, 2), np.float32), object_size=np.zeros((k, 2), np.float32),
        object_height=np.zeros((k,), np.float32), object_shape=np.zeros((k,), np.int32),
        object_category=np.zeros((k,), np.int32), object_valid=np.zeros((k,), bool))
    if n:
        out["object_xy"][:n] = np.array(placed_xy)
        out["object_size"][:n] = np.array(placed_size)
        out["object_height"][:n] = np.array(placed_h)
        out["object_shape"][:n] = np.array(placed_shape)
        out["object_category"][:n] = np.array(placed_cat)
        out["object_valid"][:n] = True
    return out


def _finish_ground(canvas: _Canvas, rng, bands) -> np.ndarray:
    """Adds per-cell texture noise and pavement tile joints; returns uint8 ground colours."""
    ground = canvas.ground
    noise = rng.normal(0.0, 1.0, canvas.semantic.shape).astype(np.float32)
    amplitude = np.select(
        [canvas.semantic == Semantic.GRASS, canvas.semantic == Semantic.ROAD,
         canvas.semantic == Semantic.SIDEWALK],
        [np.float32(11.0), np.float32(5.0), np.float32(4.0)], np.float32(2.0))
    ground = ground + (noise * amplitude)[..., None]
    res = canvas.config.resolution_m
    paved = canvas.semantic == Semantic.SIDEWALK
    for band in bands:
        tile = max(1, round(band.kind.tile_m / res))
        dist, _ = _band_distance(band, canvas.xs, canvas.ys)
        joint = ((np.arange(canvas.semantic.shape[1]) % tile == 0)[None, :]
                 | (np.arange(canvas.semantic.shape[0]) % tile == 0)[:, None])
        mask = paved & (dist < band.width) & joint
        ground[mask] *= 0.86
    return np.clip(ground, 0, 255).astype(np.uint8)


def _routing(config: WorldConfig, walkable: np.ndarray):
    """Coarse walkable grid, centreline-biased cost and its 8-connected graph."""
    f = config.route_factor
    hr, wr = walkable.shape
    coarse = walkable.reshape(hr // f, f, wr // f, f).all(axis=(1, 3))
    cell = config.route_cell_m
    clearance = scipy.ndimage.distance_transform_edt(coarse).astype(np.float32) * cell
    cost = (1.0 + config.edge_penalty * np.exp(-(clearance - 0.5 * cell) / config.edge_scale_m))
    cost = np.where(coarse, cost, np.inf).astype(np.float32)
    return (coarse, cost, clearance, _grid_graph(coarse, cost, cell),
            _grid_graph(coarse, np.ones_like(cost), cell))


def _grid_graph(walk: np.ndarray, cost: np.ndarray, cell: float) -> scipy.sparse.csr_matrix:
    hc, wc = walk.shape
    index = np.arange(hc * wc).reshape(hc, wc)
    rows, cols, weights = [], [], []
    for di, dj in ((0, 1), (1, 0), (1, 1), (1, -1)):
        i0, i1 = max(0, -di), hc - max(0, di)
        j0, j1 = max(0, -dj), wc - max(0, dj)
        a = (slice(i0, i1), slice(j0, j1))
        b = (slice(i0 + di, i1 + di), slice(j0 + dj, j1 + dj))
        ok = walk[a] & walk[b]
        if di and dj:   # no diagonal corner cutting
            ok &= walk[i0 + di:i1 + di, j0:j1] & walk[i0:i1, j0 + dj:j1 + dj]
        length = cell * math.hypot(di, dj)
        rows.append(index[a][ok])
        cols.append(index[b][ok])
        weights.append((0.5 * (cost[a][ok] + cost[b][ok]) * length).astype(np.float64))
    rows, cols, weights = map(np.concatenate, (rows, cols, weights))
    return scipy.sparse.csr_matrix((weights, (rows, cols)), shape=(hc * wc, hc * wc))


def pack_rgb(rgb) -> np.ndarray:
    """Packs colours (..., 3) in [0, 255] into uint32 (...,) = r | g << 8 | b << 16."""
    c = np.clip(np.round(np.asarray(rgb, np.float64)), 0, 255).astype(np.uint32)
    return c[..., 0] | (c[..., 1] << 8) | (c[..., 2] << 16)


def unpack_rgb(packed) -> np.ndarray:
    """Inverse of ``pack_rgb``: (...,) uint32 -> (..., 3) uint8."""
    packed = np.asarray(packed, np.uint32)
    return np.stack([(packed >> s) & 255 for s in (0, 8, 16)], -1).astype(np.uint8)


def walkable_mask(semantic: np.ndarray) -> np.ndarray:
    """Paved walkable cells (sidewalk + crosswalk), (Hr, Wr) bool."""
    return (semantic == Semantic.SIDEWALK) | (semantic == Semantic.CROSSWALK)


def _assemble(name, seed, split, config, canvas, ground, objects, crosswalks, junctions, kinds):
    walkable = walkable_mask(canvas.semantic)
    coarse, cost, clearance, graph, length_graph = _routing(config, walkable)
    world = World(
        semantic=canvas.semantic, zone=canvas.zone, facade_color=canvas.facade,
        origin=np.zeros((2,), np.float32), resolution=np.array(config.resolution_m, np.float32),
        ground_rgb=pack_rgb(ground), **objects)
    info = WorldInfo(
        name=name, seed=seed, split=split, config=config, walkable=walkable,
        route_walkable=coarse, route_cost=cost, route_clearance=clearance,
        crosswalks=crosswalks, junctions=junctions, sidewalk_types=kinds,
        sidewalk_area_m2=float((canvas.zone > 0).sum() * config.resolution_m ** 2), graph=graph,
        length_graph=length_graph)
    return world, info


def generate_world(seed: int, split: str = "train",
                   config: WorldConfig = WorldConfig()) -> tuple[World, WorldInfo]:
    """Generates the procedural city of ``seed`` in ``split`` (deterministic)."""
    actual = split_seed(seed, split)
    rng = np.random.default_rng(actual)
    kinds = SPLIT_SIDEWALK_TYPES[split]
    canvas = _Canvas(config)
    layout = _road_layout(rng, config, kinds)
    crosswalks, junctions = _paint_roads(canvas, layout, rng)

    (xc, xw, _), (yc, yw, _) = layout["x"], layout["y"]
    bands, used = [], []
    ring = (xc[0] - xw[0] / 2, yc[0] - yw[0] / 2, xc[-1] + xw[-1] / 2, yc[-1] + yw[-1] / 2)
    frame_kind = layout["frame_kind"]
    frame = _sample_band(rng, frame_kind, layout["frame_width"], ring, outside=True)
    bands.append(dataclasses.replace(frame, setback=0.0, width=layout["frame_width"]))
    used.append(frame_kind.name)
    for k in range(layout["nbx"]):
        for m in range(layout["nby"]):
            rect = (xc[k] + xw[k] / 2, yc[m] + yw[m] / 2,
                    xc[k + 1] - xw[k + 1] / 2, yc[m + 1] - yw[m + 1] / 2)
            short = min(rect[2] - rect[0], rect[3] - rect[1])
            kind = SIDEWALK_TYPES[kinds[rng.integers(len(kinds))]]
            bands.append(_sample_band(rng, kind, (short - 6.0) / 2, rect, outside=False))
            used.append(kind.name)
    fields = [_paint_band(canvas, band) for band in bands]

    # Crosswalk landings are paved, and kept free of objects.
    forbidden = np.zeros(canvas.semantic.shape, bool)
    for x0, y0, x1, y1 in crosswalks:
        walk_x = (x1 - x0) > (y1 - y0)   # spans the road along x: the walker moves along x
        pad = 2.5
        land = (canvas.rect_mask(x0 - pad, y0 - 0.3, x1 + pad, y1 + 0.3) if walk_x
                else canvas.rect_mask(x0 - 0.3, y0 - pad, x1 + 0.3, y1 + pad))
        grass = land & (canvas.semantic == Semantic.GRASS) & (canvas.zone == Zone.NEAR_ROAD)
        canvas.paint(grass, Semantic.SIDEWALK, canvas.pavement[grass] * 0.93, Zone.NEAR_ROAD)
        forbidden |= canvas.rect_mask(x0 - 2.5, y0 - 2.5, x1 + 2.5, y1 + 2.5)
    _paint_lots(canvas, rng, layout["extent"])
    objects = _place_objects(canvas, rng, bands, fields, forbidden, config.max_objects)
    ground = _finish_ground(canvas, rng, bands)
    return _assemble(f"{split}-{seed}", actual, split, config, canvas, ground, objects,
                     crosswalks, junctions, tuple(used))


# ---------------------------------------------------------------------------------------------
# Routes and tasks


def _to_cell(info: WorldInfo, xy) -> tuple[int, int]:
    cell = info.config.route_cell_m
    hc, wc = info.route_walkable.shape
    j = int(np.clip(np.floor(xy[0] / cell), 0, wc - 1))
    i = int(np.clip(np.floor(xy[1] / cell), 0, hc - 1))
    return i, j


def _snap(info: WorldInfo, xy) -> int:
    """Index of the coarse walkable node nearest to ``xy``."""
    i, j = _to_cell(info, xy)
    if not info.route_walkable[i, j]:
        walk = info.route_walkable
        rows, cols = np.nonzero(walk)
        best = np.argmin((rows - i) ** 2 + (cols - j) ** 2)
        i, j = rows[best], cols[best]
    return int(i * info.route_walkable.shape[1] + j)


def _node_xy(info: WorldInfo, nodes) -> np.ndarray:
    wc = info.route_walkable.shape[1]
    cell = info.config.route_cell_m
    nodes = np.asarray(nodes)
    return np.stack([(nodes % wc + 0.5) * cell, (nodes // wc + 0.5) * cell], -1).astype(np.float32)


def segment_walkable(world: World, a, b, step_m: float = 0.1) -> bool:
    """True when every point of segment a-b (m) lies on a paved walkable cell."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    n = max(2, int(np.ceil(np.hypot(*(b - a)) / step_m)) + 1)
    pts = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
    return bool(points_walkable(world, pts).all())


def semantic_at_points(world: World, xy) -> tuple[np.ndarray, np.ndarray]:
    """(Semantic class (...,) uint8, inside the raster (...,) bool) of points (..., 2) m; points
    off the raster read the nearest edge cell."""
    xy = np.asarray(xy, np.float64)
    ij = np.floor((xy - np.asarray(world.origin, np.float64)) / float(world.resolution)).astype(np.int64)
    hr, wr = world.semantic.shape
    inside = (ij[..., 0] >= 0) & (ij[..., 0] < wr) & (ij[..., 1] >= 0) & (ij[..., 1] < hr)
    return np.asarray(world.semantic)[np.clip(ij[..., 1], 0, hr - 1), np.clip(ij[..., 0], 0, wr - 1)], inside


def points_walkable(world: World, xy) -> np.ndarray:
    """(N,) bool: points (N, 2) m lie on paved walkable cells (False off the raster)."""
    sem, inside = semantic_at_points(world, xy)
    return inside & walkable_mask(sem)


def _simplify(world: World, points: np.ndarray, tolerance_m: float) -> np.ndarray:
    curve = points.astype(np.float32).reshape(-1, 1, 2)
    simple = cv2.approxPolyDP(curve, tolerance_m, closed=False).reshape(-1, 2)
    if all(segment_walkable(world, p, q) for p, q in zip(simple[:-1], simple[1:])):
        return simple
    return points


def plan_route(world: World, info: WorldInfo, start_xy, goal_xy) -> np.ndarray:
    """Shortest centreline-biased walkable path from start to goal: (M, 2) float32 metres.

    Dijkstra on the coarse walkable grid (cost grows near the edges of sidewalks and
    crosswalks), smoothed and simplified into a polyline whose segments stay on paved
    walkable cells. Start and goal are snapped to the nearest walkable node when needed.
    """
    start_xy = np.asarray(start_xy, np.float32).reshape(-1)
    goal_xy = np.asarray(goal_xy, np.float32).reshape(-1)
    for name, v in (("start_xy", start_xy), ("goal_xy", goal_xy)):
        if v.shape != (2,) or not np.all(np.isfinite(v)):
            raise ValueError(f"{name} must be 2 finite numbers, got {v}")
    source, target = _snap(info, start_xy), _snap(info, goal_xy)
    _, pred = scipy.sparse.csgraph.dijkstra(info.graph, directed=False, indices=source,
                                            return_predecessors=True)
    if source != target and pred[target] < 0:
        raise ValueError(f"goal_xy {goal_xy} is not reachable from start_xy {start_xy}")
    nodes = [target]
    while nodes[-1] != source:
        nodes.append(pred[nodes[-1]])
    path = _node_xy(info, nodes[::-1])
    if points_walkable(world, start_xy[None])[0]:
        path = np.concatenate([start_xy[None], path[1:]]) if len(path) > 1 else start_xy[None]
    if points_walkable(world, goal_xy[None])[0]:
        path = np.concatenate([path[:-1], goal_xy[None]]) if len(path) > 1 else goal_xy[None]
    if len(path) < 2:
        return np.stack([path[0], path[0]]).astype(np.float32)
    if len(path) > 4:
        kernel = np.ones(5) / 5.0
        padded = np.concatenate([np.repeat(path[:1], 2, 0), path, np.repeat(path[-1:], 2, 0)])
        smooth = np.stack([np.convolve(padded[:, d], kernel, "valid") for d in range(2)], -1)
        smooth[0], smooth[-1] = path[0], path[-1]
        if all(segment_walkable(world, p, q) for p, q in zip(smooth[:-1], smooth[1:])):
            path = smooth
    return _simplify(world, path, 0.3).astype(np.float32)


def route_length(route) -> float:
    """Arc length (m) of a polyline (M, 2)."""
    route = np.asarray(route, np.float64)
    return float(np.hypot(*np.diff(route, axis=0).T).sum())


def _resample(route: np.ndarray, step_m: float) -> np.ndarray:
    route = np.asarray(route, np.float64)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(route, axis=0).T))])
    if s[-1] <= 0:
        return route[:1]
    t = np.arange(0.0, s[-1] + 1e-9, step_m)
    return np.stack([np.interp(t, s, route[:, 0]), np.interp(t, s, route[:, 1])], -1)


def count_turns(route, threshold_rad: float = math.pi / 3, step_m: float = 2.0) -> int:
    """Number of turns (heading changes beyond ``threshold_rad``) along a polyline (M, 2)."""
    pts = _resample(route, step_m)
    if len(pts) < 3:
        return 0
    heading = np.arctan2(*np.diff(pts, axis=0).T[::-1])
    turns, ref = 0, heading[0]
    for h in heading[1:]:
        if abs(math.remainder(h - ref, 2 * math.pi)) > threshold_rad:
            turns += 1
            ref = h
    return turns


def _free_nodes(world: World, info: WorldInfo, min_edge_m: float, min_object_m: float):
    """Coarse nodes on sidewalk (not crosswalk) with clearance from edges and objects."""
    ok = info.route_walkable & (info.route_clearance >= min_edge_m)
    f = info.config.route_factor
    hr, wr = world.semantic.shape
    sidewalk = (np.asarray(world.semantic) == Semantic.SIDEWALK).reshape(
        hr // f, f, wr // f, f).all(axis=(1, 3))
    ok &= sidewalk
    nodes = np.flatnonzero(ok)
    xy = _node_xy(info, nodes)
    valid = np.asarray(world.object_valid)
    if valid.any():
        obj = np.asarray(world.object_xy)[valid]
        rad = np.hypot(*np.asarray(world.object_size)[valid].T)
        near = np.zeros(len(nodes), bool)
        for chunk in range(0, len(obj), 64):
            d = np.hypot(*(xy[:, None, :] - obj[None, chunk:chunk + 64]).transpose(2, 0, 1))
            near |= (d - rad[None, chunk:chunk + 64] < min_object_m).any(axis=1)
        nodes = nodes[~near]
    return nodes


def sample_task(world: World, info: WorldInfo, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Start pose (3,) [x, y, yaw], goal (2,) and reference route (M, 2); deterministic in rng.

    The start is an interior sidewalk node clear of objects, facing along the route; the goal
    lies 60-200 m away along the network (>= 30 m when the map is small), preferring routes
    with 1-4 turns. ``rng`` is a numpy Generator or an int seed.
    """
    rng = np.random.default_rng(rng)
    nodes = _free_nodes(world, info, min_edge_m=1.0, min_object_m=1.2)
    if len(nodes) < 2:
        raise ValueError(f"world {info.name} has no free sidewalk to start a task on")
    route, start, goal = None, None, None
    for _ in range(4):
        start = nodes[rng.integers(len(nodes))]
        length = scipy.sparse.csgraph.dijkstra(info.length_graph, directed=False,
                                               indices=start)[nodes]
        goals = nodes[(length >= 60.0) & (length <= 200.0)]
        if len(goals) == 0:
            goals = nodes[np.isfinite(length) & (length >= 30.0)]
        if len(goals) == 0:
            continue
        for _ in range(6):
            goal = goals[rng.integers(len(goals))]
            start_xy, goal_xy = _node_xy(info, [start, goal])
            route = plan_route(world, info, start_xy, goal_xy)
            if 1 <= count_turns(route) <= 4 and route_length(route) >= 30.0:
                break
        if route is not None and route_length(route) >= 30.0:
            break
    if route is None:
        raise ValueError(f"world {info.name} has no pair of sidewalk nodes >= 30 m apart")
    d = route[1] - route[0]
    yaw = math.atan2(float(d[1]), float(d[0]))
    start_pose = np.array([route[0, 0], route[0, 1], yaw], np.float32)
    return start_pose, route[-1].astype(np.float32), route


# ---------------------------------------------------------------------------------------------
# Named scenarios


def _c_turn(config: WorldConfig):
    """~60 m, 8 m wide C-shaped sidewalk bending right along a curved road (HTL ablation)."""
    rng = np.random.default_rng(_C_TURN_SEED)
    canvas = _Canvas(config)
    lx = config.raster_shape[1] * config.resolution_m
    ly = config.raster_shape[0] * config.resolution_m
    width, straight, radius = 8.0, 15.0, 30.0 / math.pi
    # Centreline: east along y = cy + R from x = cx - straight, clockwise half circle around
    # (cx, cy), west along y = cy - R back to x = cx - straight.
    cx, cy = lx / 2 + 4.0, ly / 2
    xs, ys = canvas.xs, canvas.ys
    on_arc = xs >= cx
    radial = np.where(on_arc, np.hypot(xs - cx, ys - cy), np.abs(ys - cy))
    in_span = on_arc | (xs >= cx - straight - 6.0)
    # Signed offset from the centreline, positive towards the outside of the C (walker's left).
    offset = np.broadcast_to(radial - radius, canvas.semantic.shape)
    in_span = np.broadcast_to(in_span, canvas.semantic.shape)
    sidewalk = in_span & (np.abs(offset) < width / 2)
    road = in_span & (offset <= -width / 2) & (offset > -width / 2 - 7.0)
    lawn = in_span & (offset <= -width / 2 - 7.0)
    pave = np.array(SIDEWALK_TYPES["boulevard"].pavement_rgb, np.float32)
    canvas.paint(road, Semantic.ROAD, ROAD_RGB)
    centre_line = road & (np.abs(offset + width / 2 + 3.5) < config.resolution_m * 0.5)
    canvas.paint(centre_line, Semantic.LANE_MARKING, CENTRE_LINE_RGB)
    canvas.paint(lawn, Semantic.GRASS, GRASS_RGB)
    d_kerb = offset + width / 2
    canvas.paint(sidewalk & (d_kerb < 1.5), Semantic.SIDEWALK, pave * 0.93, Zone.NEAR_ROAD)
    canvas.paint(sidewalk & (d_kerb >= 1.5) & (d_kerb < 6.5), Semantic.SIDEWALK, pave, Zone.MAIN)
    canvas.paint(sidewalk & (d_kerb >= 6.5), Semantic.SIDEWALK, pave * 0.96, Zone.FAR)
    _paint_lots(canvas, rng, (lx, ly), grass_fraction=0.0)

    s = np.linspace(0.0, 1.0, 16)
    leg_in = np.stack([cx - straight + straight * s, np.full_like(s, cy + radius)], -1)
    theta = np.pi / 2 - np.pi * np.linspace(0.0, 1.0, 41)[1:-1]
    arc = np.stack([cx + radius * np.cos(theta), cy + radius * np.sin(theta)], -1)
    leg_out = np.stack([cx - straight * s, np.full_like(s, cy - radius)], -1)
    route = np.concatenate([leg_in, arc, leg_out]).astype(np.float32)

    def along(offset_m, spacing):
        pts = _resample(route, spacing)[1:-1]
        tangent = np.gradient(pts, axis=0)
        normal_left = np.stack([-tangent[:, 1], tangent[:, 0]], -1)
        normal_left /= np.linalg.norm(normal_left, axis=1, keepdims=True)
        return pts + offset_m * normal_left

    names = [("tree", p) for p in along(-(width / 2 - 0.75), 9.0)]
    names += [("bench" if k % 2 else "bin", p) for k, p in enumerate(along(width / 2 - 0.6, 12.0))]
    k = config.max_objects
    objects = dict(
        object_xy=np.zeros((k, 2), np.float32), object_size=np.zeros((k, 2), np.float32),
        object_height=np.zeros((k,), np.float32), object_shape=np.zeros((k,), np.int32),
        object_category=np.zeros((k,), np.int32), object_valid=np.zeros((k,), bool))
    for n, (name, p) in enumerate(names[:k]):
        spec = OBJECT_SPECS[name]
        objects["object_xy"][n] = p
        objects["object_size"][n] = (spec.size[0], spec.size[0]) if spec.shape == CYLINDER \
            else (spec.size[1], spec.size[1])
        objects["object_height"][n] = spec.height[0]
        objects["object_shape"][n] = spec.shape
        objects["object_category"][n] = OBJECT_CATEGORIES.index(name)
        objects["object_valid"][n] = True
    ground = _finish_ground(canvas, rng, [])
    world, info = _assemble("c_turn", -1, "c_turn", config, canvas, ground, objects,
                            np.zeros((0, 4), np.float32), np.zeros((0, 3), np.float32),
                            ("boulevard",))
    start = route[0]
    yaw = math.atan2(float(route[1, 1] - route[0, 1]), float(route[1, 0] - route[0, 0]))
    return world, info, np.array([start[0], start[1], yaw], np.float32), route[-1].copy(), route


def make_scenario(name: str, config: WorldConfig = WorldConfig()):
    """Named scenario -> (World, WorldInfo, start_pose (3,), goal_xy (2,), route (M, 2))."""
    if name not in SCENARIOS:
        raise ValueError(f"scenario must be one of {SCENARIOS}, got {name!r}")
    return _c_turn(config)
