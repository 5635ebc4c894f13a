"""Pure-JAX camera renderer over a World raster (jit and vmap friendly).

Each pixel column is a horizontal ray from the camera. Façades: the column ray is
sampled over the raster (spacing ``march_step_m`` growing with distance) and the
first building sample is refined by bisection. Ground: per-pixel floor casting (the
ground point of a pixel is found in closed form from its elevation). Objects and
pedestrians: analytic vertical cylinders and axis-aligned boxes, intersected per
column, nearest ``layers`` kept; the rows they cover follow from their height
interval. Distance fades towards the horizon colour.

All per-column work (rays, hits, colours) is done once per column; the per-pixel
stage only compares the pixel's slope with per-column thresholds and selects packed
uint32 colours, which keeps the XLA CPU loops short.

Camera frame: x forward, y left; column 0 is the left edge of an image, row 0 the
top. Poses are world ENU [x, y, yaw] with yaw CCW from +x.
"""
from __future__ import annotations

import dataclasses
import enum
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from urbanvla_jax.sim.world import BOX, OBJECT_CATEGORIES, SEMANTIC_RGB, Semantic, World, pack_rgb


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Camera rig: image size, field of view, mount height (m), azimuths (rad, CCW)."""

    height: int = 64
    width: int = 64
    hfov_deg: float = 90.0
    camera_height_m: float = 1.2
    azimuths: tuple = (0.0, math.pi / 2, -math.pi / 2, math.pi)
    names: tuple = ("front", "left", "right", "rear")
    max_range_m: float = 40.0
    march_step_m: float = 0.3          # façade ray sample spacing at the camera...
    march_growth: float = 0.04         # ...growing by this fraction of the distance
    refine_steps: int = 5              # bisection steps after the first building sample
    max_visible_cylinders: int = 24    # nearest round objects + pedestrians per frame
    max_visible_trees: int = 12        # nearest tree canopies per frame
    max_visible_boxes: int = 8         # nearest benches, planters, bike racks per frame
    layers: int = 3                    # nearest primitive hits kept per pixel column
    pedestrian_radius_m: float = 0.3
    pedestrian_height_m: float = 1.7

    def __post_init__(self):
        if self.height < 2 or self.width < 2:
            raise ValueError(f"height and width must be >= 2, got {self.height}x{self.width}")
        if not 1.0 <= self.hfov_deg <= 170.0:
            raise ValueError(f"hfov_deg must be in [1, 170], got {self.hfov_deg}")
        if len(self.azimuths) != len(self.names) or not self.azimuths:
            raise ValueError(f"azimuths and names must be non-empty and of equal length, got "
                             f"{len(self.azimuths)} and {len(self.names)}")
        if self.march_growth < 0:
            raise ValueError(f"march_growth must be >= 0, got {self.march_growth}")
        for name in ("camera_height_m", "max_range_m", "march_step_m"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        counts = (self.max_visible_cylinders, self.max_visible_trees, self.max_visible_boxes,
                  self.layers)
        if min(counts) < 1 or self.refine_steps < 0:
            raise ValueError(f"max_visible_* and layers must be >= 1 and refine_steps >= 0, got "
                             f"{counts} and {self.refine_steps}")

    @property
    def num_cameras(self) -> int:
        return len(self.azimuths)

    @property
    def focal_px(self) -> float:
        return (self.width / 2) / math.tan(math.radians(self.hfov_deg) / 2)


SKY_ZENITH = np.array([96, 150, 214], np.float32)
HORIZON = np.array([196, 210, 226], np.float32)
SUN = np.array([0.6, 0.8], np.float32)             # horizontal light direction (world)
CANOPY, PEDESTRIAN = len(OBJECT_CATEGORIES), len(OBJECT_CATEGORIES) + 1
_NO_HIT = 1e30                                    # finite "no hit" distance (m)

# Per category: colours of three height bands and the two band limits (m).
_BANDS = {
    "tree": ([(96, 70, 46)] * 3, (99.0, 99.0)),
    "pole": ([(112, 112, 118)] * 3, (99.0, 99.0)),
    "hydrant": ([(196, 40, 34), (196, 40, 34), (140, 28, 26)], (0.55, 0.55)),
    "bench": ([(128, 88, 54)] * 3, (99.0, 99.0)),
    "planter": ([(156, 96, 68), (70, 128, 54), (70, 128, 54)], (0.5, 0.5)),
    "bin": ([(44, 82, 56)] * 3, (99.0, 99.0)),
    "cone": ([(242, 118, 28), (240, 240, 240), (242, 118, 28)], (0.3, 0.45)),
    "bollard": ([(72, 72, 78), (230, 196, 40), (230, 196, 40)], (0.7, 0.7)),
    "sign": ([(120, 120, 124), (40, 84, 186), (40, 84, 186)], (1.8, 1.8)),
    "bike_rack": ([(176, 176, 182)] * 3, (99.0, 99.0)),
    "canopy": ([(52, 112, 46), (58, 124, 50), (66, 136, 56)], (4.0, 6.0)),
    "pedestrian": ([(44, 48, 64), (150, 60, 60), (222, 182, 150)], (0.85, 1.5)),
}
_ORDER = OBJECT_CATEGORIES + ("canopy", "pedestrian")
BAND_RGB = np.array([_BANDS[n][0] for n in _ORDER], np.float32)        # (12, 3, 3)
BAND_LIMITS = np.array([_BANDS[n][1] for n in _ORDER], np.float32)     # (12, 2)
SHIRTS = np.array([(150, 60, 60), (52, 92, 160), (60, 140, 90), (200, 170, 60),
                   (120, 70, 140), (220, 220, 220), (30, 30, 36), (200, 110, 40)], np.float32)
CANOPY_RADIUS_SCALE, CANOPY_BASE = 5.0, 0.45     # canopy: 5x trunk radius, from 45% height


def _pixel_geometry(config: CameraConfig):
    """Static per-column angle (W,) rad (+ = left) and per-pixel slope (H, W) (dz per metre)."""
    f = config.focal_px
    u = (config.width / 2 - (np.arange(config.width) + 0.5)) / f
    v = (config.height / 2 - (np.arange(config.height) + 0.5)) / f
    slope = v[:, None] / np.sqrt(1.0 + u[None, :] ** 2)
    return np.arctan(u).astype(np.float32), slope.astype(np.float32)


def _lookup(world: World, xy):
    """Flat raster index and in-raster mask of points (..., 2) m."""
    hr, wr = world.semantic.shape[-2:]
    rel = (xy - world.origin) / world.resolution
    j = jnp.floor(rel[..., 0]).astype(jnp.int32)
    i = jnp.floor(rel[..., 1]).astype(jnp.int32)
    inside = (i >= 0) & (i < hr) & (j >= 0) & (j < wr)
    return jnp.clip(i, 0, hr - 1) * wr + jnp.clip(j, 0, wr - 1), inside, j


def _is_building(world: World, xy):
    flat, inside, _ = _lookup(world, xy)
    return inside & (world.semantic.reshape(-1)[flat] == Semantic.BUILDING)


def _march_distances(config: CameraConfig) -> np.ndarray:
    """Sample distances (S,) m along a column ray: fine near the camera, coarser far away
    (buildings are metres thick, and far façades cover few pixels)."""
    t = [config.march_step_m]
    while t[-1] < config.max_range_m:
        t.append(t[-1] + config.march_step_m + config.march_growth * t[-1])
    return np.minimum(np.array(t, np.float32), config.max_range_m)


def _march_walls(world: World, origin, dirs, config: CameraConfig):
    """First façade hit along each column ray.

    Returns distance (C, W) m (inf when none within range), façade colour (C, W, 3) float,
    along-wall coordinate (C, W) m and whether the face is normal to x (C, W) bool.
    """
    t = jnp.asarray(_march_distances(config))
    pts = origin + t[:, None, None, None] * dirs                          # (S, C, W, 2)
    flat, inside, _ = _lookup(world, pts)
    # Index arithmetic in its own vectorised loop; the gather loop then only gathers.
    flat = _identity_copy(jnp.where(inside, flat, -1).astype(jnp.float32)).astype(jnp.int32)
    hit = (flat >= 0) & (world.semantic.reshape(-1)[jnp.maximum(flat, 0)] == Semantic.BUILDING)
    any_hit = hit.any(axis=0)
    first = jnp.argmax(hit, axis=0)
    hi = t[first]
    lo = jnp.where(first > 0, t[jnp.maximum(first - 1, 0)], 0.0)

    def bisect(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        inside = _is_building(world, origin + mid[..., None] * dirs)
        return jnp.where(inside, lo, mid), jnp.where(inside, mid, hi)

    lo, hi = jax.lax.fori_loop(0, config.refine_steps, bisect, (lo, hi))
    p_lo, p_hi = origin + lo[..., None] * dirs, origin + hi[..., None] * dirs
    flat, _, j_hi = _lookup(world, p_hi)
    _, _, j_lo = _lookup(world, p_lo)
    x_face = j_hi != j_lo
    along = jnp.where(x_face, p_hi[..., 1], p_hi[..., 0])
    colour = world.facade_color.reshape(-1, 3)[flat].astype(jnp.float32)
    return jnp.where(any_hit, hi, jnp.inf), colour, along, x_face


def _nearest(score, m):
    """Indices (m,) of the m smallest finite scores and their validity."""
    m = min(m, score.shape[0])
    _, idx = jax.lax.top_k(-score, m)
    return idx, jnp.isfinite(score[idx])


def _visible_primitives(world: World, origin, ped_xy, ped_valid, config: CameraConfig):
    """Nearest cylinders (objects, pedestrians, tree canopies) and boxes within range.

    Returns two dicts of per-primitive arrays: cylinders (Qc,) and boxes (Qb,), each with
    xy (Q, 2), size (Q, 2), category, z0/z1 (height interval, m), valid, shirt (Q, 3).
    """
    k = world.object_xy.shape[0]
    n_ped = ped_xy.shape[0]
    xy = jnp.concatenate([world.object_xy, ped_xy], 0)
    size = jnp.concatenate([world.object_size,
                            jnp.full((n_ped, 2), config.pedestrian_radius_m, jnp.float32)], 0)
    is_box = jnp.concatenate([world.object_shape == BOX, jnp.zeros(n_ped, bool)], 0)
    category = jnp.concatenate([world.object_category,
                                jnp.full(n_ped, PEDESTRIAN, jnp.int32)], 0)
    height = jnp.concatenate([world.object_height,
                              jnp.full(n_ped, config.pedestrian_height_m, jnp.float32)], 0)
    valid = jnp.concatenate([world.object_valid, ped_valid], 0)
    shirt = jnp.asarray(SHIRTS)[jnp.maximum(jnp.arange(k + n_ped) - k, 0) % len(SHIRTS)]
    is_tree = category == OBJECT_CATEGORIES.index("tree")
    dist = jnp.hypot(*(xy - origin).T)
    in_range = valid & (dist - jnp.hypot(size[:, 0], size[:, 1]) < config.max_range_m)
    canopy_range = valid & is_tree & (dist - CANOPY_RADIUS_SCALE * size[:, 0]
                                      < config.max_range_m)

    def gather(idx, ok, **override):
        out = dict(xy=xy[idx], size=size[idx], category=category[idx], z0=jnp.zeros(idx.shape),
                   z1=height[idx], valid=ok, shirt=shirt[idx])
        out.update({key: fn(idx) for key, fn in override.items()})
        return out

    cyl_idx, cyl_ok = _nearest(jnp.where(in_range & ~is_box, dist, jnp.inf),
                               config.max_visible_cylinders)
    tree_idx, tree_ok = _nearest(jnp.where(canopy_range, dist, jnp.inf), config.max_visible_trees)
    box_idx, box_ok = _nearest(jnp.where(in_range & is_box, dist, jnp.inf),
                               config.max_visible_boxes)
    canopies = gather(tree_idx, tree_ok, size=lambda i: CANOPY_RADIUS_SCALE * size[i],
                      category=lambda i: jnp.full(i.shape, CANOPY, jnp.int32),
                      z0=lambda i: CANOPY_BASE * height[i])
    cylinders = jax.tree.map(lambda a, b: jnp.concatenate([a, b], 0),
                             gather(cyl_idx, cyl_ok), canopies)
    return cylinders, gather(box_idx, box_ok)


def _cylinder_hits(prims, origin, dx, dy):
    """Entry/exit distances, hit mask and sun shading of column rays vs vertical cylinders.

    prims arrays broadcast against the ray direction components dx, dy (e.g. (Q,) against
    (C, W, 1), or (C, W) against (C, W)). Two-component products are written out: XLA CPU
    lowers tiny reductions to slow kernels.
    """
    rx, ry = origin[0] - prims["xy"][..., 0], origin[1] - prims["xy"][..., 1]
    radius = prims["size"][..., 0]
    b = dx * rx + dy * ry
    disc = b * b - (rx * rx + ry * ry - radius * radius)
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    t0, t1 = -b - sq, -b + sq
    sun = ((rx + t0 * dx) * SUN[0] + (ry + t0 * dy) * SUN[1]) / jnp.maximum(radius, 1e-6)
    return t0, t1, disc >= 0.0, sun


def _box_hits(prims, origin, dx, dy):
    """Entry/exit distances, hit mask and sun shading of column rays vs axis-aligned boxes."""
    rx, ry = origin[0] - prims["xy"][..., 0], origin[1] - prims["xy"][..., 1]
    hx, hy = prims["size"][..., 0], prims["size"][..., 1]
    sx = jnp.where(jnp.abs(dx) < 1e-9, 1e-9, dx)
    sy = jnp.where(jnp.abs(dy) < 1e-9, 1e-9, dy)
    ax, bx = (-hx - rx) / sx, (hx - rx) / sx
    ay, by = (-hy - ry) / sy, (hy - ry) / sy
    x0, x1 = jnp.minimum(ax, bx), jnp.maximum(ax, bx)
    y0, y1 = jnp.minimum(ay, by), jnp.maximum(ay, by)
    t0, t1 = jnp.maximum(x0, y0), jnp.minimum(x1, y1)
    # The entry face is normal to the axis whose slab is entered last, facing the camera.
    sun = -jnp.where(x0 >= y0, jnp.sign(dx) * SUN[0], jnp.sign(dy) * SUN[1])
    return t0, t1, t1 >= t0, sun


def _hits(prims, origin, dx, dy, t_wall, config: CameraConfig):
    """Ray hits of mixed primitives (``box`` flag selects the shape); entry clamped >= 0.05 m."""
    cyl, box = _cylinder_hits(prims, origin, dx, dy), _box_hits(prims, origin, dx, dy)
    t0, t1, ok, sun = (jnp.where(prims["box"], b, c) for c, b in zip(cyl, box))
    t0 = jnp.maximum(t0, 0.05)
    ok &= prims["valid"] & (t1 > 0.0) & (t0 < t_wall) & (t0 < config.max_range_m)
    return t0, jnp.maximum(t1, t0), ok, 0.62 + 0.38 * jnp.maximum(sun, 0.0)


def _column_layers(prims_pair, origin, dirs, t_wall, config: CameraConfig):
    """Nearest ``layers`` primitive hits per column: list of dicts of (C, W) arrays."""
    cylinders, boxes = prims_pair
    prims = jax.tree.map(lambda a, b: jnp.concatenate([a, b], 0), cylinders, boxes)
    prims["box"] = jnp.arange(prims["valid"].shape[0]) >= cylinders["valid"].shape[0]
    dx, dy = dirs[..., 0], dirs[..., 1]
    t0, _, ok, _ = _hits(prims, origin, dx[..., None], dy[..., None], t_wall[..., None], config)
    # Nearest hits by a plain integer min over (distance bits | slot): positive floats order
    # like their bit patterns, and one reduction yields distance and slot together (argmin
    # and top_k are much slower on XLA CPU).
    q = t0.shape[-1]
    slot_bits = max(1, (q - 1).bit_length())
    invalid = jnp.int32(0x7F800000)                       # bit pattern of +inf
    # Hit distances computed once (the key below feeds several reductions, each of which
    # would otherwise recompute every ray-primitive intersection).
    nearest = _identity_copy(jnp.where(ok, t0, _NO_HIT))
    bits = jax.lax.bitcast_convert_type(jnp.where(nearest < _NO_HIT, nearest, jnp.inf),
                                        jnp.int32)
    key = (bits & ~jnp.int32((1 << slot_bits) - 1)) | jnp.arange(q, dtype=jnp.int32)
    # Per-primitive attributes as one (Q, A) table: a one-hot matmul picks a column's primitive.
    # A dot is never fused into its consumers, so picked values are computed once per column
    # (a gather here would be re-evaluated for every pixel of the column).
    table = jnp.concatenate([prims["xy"], prims["size"], prims["z0"][:, None],
                             prims["z1"][:, None], prims["category"][:, None].astype(jnp.float32),
                             prims["shirt"], prims["box"][:, None].astype(jnp.float32),
                             prims["valid"][:, None].astype(jnp.float32)], 1)
    layers = []
    for _ in range(min(config.layers, q)):
        best = jnp.min(key, axis=-1)                                       # (C, W)
        onehot = key == best[..., None]
        a = jnp.einsum("...q,qa->...a", onehot.astype(jnp.float32), table,
                       precision=jax.lax.Precision.HIGHEST)
        chosen = dict(xy=a[..., 0:2], size=a[..., 2:4], z0=a[..., 4], z1=a[..., 5],
                      category=a[..., 6].astype(jnp.int32), shirt=a[..., 7:10],
                      box=a[..., 10] > 0.5, valid=a[..., 11] > 0.5)
        t0_l, t1_l, ok_l, shade = _hits(chosen, origin, dx, dy, t_wall, config)
        ok_l &= best < invalid
        layers.append(dict(t0=jnp.where(ok_l, t0_l, 1.0), t1=jnp.where(ok_l, t1_l, 1.0),
                           ok=ok_l, shade=shade, z0=chosen["z0"], z1=chosen["z1"],
                           category=chosen["category"], shirt=chosen["shirt"]))
        key = jnp.where(onehot, jnp.int32(0x7FFFFFFF), key)
    return layers


def _layer_palette(layer, fog):
    """Colours (C, W, 5, 3) of one hit layer: three height bands, top cap, underside."""
    rgb = jnp.asarray(BAND_RGB)[layer["category"]]                         # (C, W, 3, 3)
    torso = (layer["category"] == PEDESTRIAN)[..., None]
    rgb = rgb.at[..., 1, :].set(jnp.where(torso, layer["shirt"], rgb[..., 1, :]))
    side = rgb * layer["shade"][..., None, None]
    top = rgb[..., 2, :] * 1.05
    bottom = rgb[..., 0, :] * 0.55
    return _fogged(jnp.concatenate([side, top[..., None, :], bottom[..., None, :]], -2),
                   fog[..., None, None])


def _fogged(rgb, fog):
    return rgb + (HORIZON - rgb) * fog


def _fog_weight(depth, max_range_m):
    """Fraction of the horizon colour mixed in at distance ``depth`` (m); numpy or jax."""
    x = (depth / max_range_m).clip(0.0, 1.0)
    return x * (x ** 0.5) * 0.7


def _fog(depth, config):
    return _fog_weight(depth, config.max_range_m)


def _pack(rgb):
    """Packs colours (..., 3) in [0, 255] into uint32 (...,) = r | g << 8 | b << 16."""
    c = jnp.clip(jnp.round(rgb), 0, 255).astype(jnp.uint32)
    return c[..., 0] | (c[..., 1] << 8) | (c[..., 2] << 16)


def _building_height(colour):
    """Height (m) of a building from its façade colour: a cheap deterministic hash, 6-24 m."""
    c = colour.astype(jnp.int32)
    return 6.0 + ((c[..., 0] * 3 + c[..., 1] * 5 + c[..., 2] * 7) % 19).astype(jnp.float32)


def _ground(world: World, origin, dirs, ground_dist):
    """Packed ground albedo (C, Hg, W) of the rows below the horizon (floor casting).

    ground_dist: (Hg, W) constant horizontal distance (m) at which each pixel ray meets the
    ground. Points off the raster get the horizon colour.
    """
    pts = origin + ground_dist[None, :, :, None] * dirs[:, None]
    flat, inside, _ = _lookup(world, pts)
    # Index arithmetic in its own vectorised loop; the gather loop then only gathers.
    flat = _identity_copy(jnp.where(inside, flat, -1).astype(jnp.float32)).astype(jnp.int32)
    inside, flat = flat >= 0, jnp.maximum(flat, 0)
    if world.ground_rgb is not None:
        packed = world.ground_rgb.reshape(-1)[flat]
    else:
        packed = jnp.asarray(pack_rgb(SEMANTIC_RGB))[world.semantic.reshape(-1)[flat]]
    return jnp.where(inside, packed, jnp.uint32(pack_rgb(HORIZON)))


def _ground_class(world: World, origin, dirs, ground_dist):
    """PixelClass (C, Hg, W) int32 of the rows below the horizon; off the raster is SKY."""
    pts = origin + ground_dist[None, :, :, None] * dirs[:, None]
    flat, inside, _ = _lookup(world, pts)
    semantic = world.semantic.reshape(-1)[flat].astype(jnp.int32)
    return jnp.where(inside, jnp.asarray(_GROUND_CLASS)[semantic], PixelClass.SKY)


def _identity_copy(x, axis_size=None):
    """Exact copy of a finite float array (..., n) computed into a buffer of its own.

    XLA never fuses a dot into its consumers, so an identity matmul ends a fusion: the
    gathers or per-column work before it run once, and the loops after it contain no
    gathers, which lets XLA CPU vectorise them.
    """
    return jnp.einsum("...n,nm->...m", x, jnp.eye(x.shape[-1], dtype=x.dtype),
                      precision=jax.lax.Precision.HIGHEST)


def _blend_packed(packed, target, weight):
    """Per-channel mix of packed colours towards ``target`` by ``weight`` in [0, 1]."""
    w = jnp.round(weight * 256.0).astype(jnp.uint32)
    out = jnp.zeros_like(packed)
    for shift in (0, 8, 16):
        a = (packed >> shift) & 255
        b = (target >> shift) & 255
        out = out | ((((256 - w) * a + w * b) >> 8) << shift)
    return out


def _validate(world: World, pose, ped_xy, ped_valid):
    if world.semantic.ndim != 2:
        raise ValueError(f"world.semantic must be (Hr, Wr) (vmap over batches), got "
                         f"{world.semantic.shape}")
    if world.semantic.size >= 2 ** 24:
        raise ValueError(f"world rasters must have < 2**24 cells (float32-exact cell indices), "
                         f"got {world.semantic.shape}")
    if pose.shape != (3,):
        raise ValueError(f"pose must be (3,) [x, y, yaw], got {pose.shape}")
    if ped_xy.ndim != 2 or ped_xy.shape[-1] != 2 or ped_valid.shape != ped_xy.shape[:1]:
        raise ValueError(f"ped_xy must be (P, 2) and ped_valid (P,), got {ped_xy.shape} and "
                         f"{ped_valid.shape}")


class PixelClass(enum.IntEnum):
    """What the ray of a pixel hits (``render_labelled``): the renderer's privileged labels."""

    SIDEWALK = 0
    CROSSWALK = 1
    ROAD = 2
    LANE_MARKING = 3
    BUILDING = 4
    VEGETATION = 5        # grass, tree trunks and canopies
    OBJECT = 6            # poles, hydrants, benches, planters, bins, cones, bollards, signs, racks
    PEDESTRIAN = 7
    SKY = 8               # nothing within range (also the ground beyond the world's raster)


NUM_PIXEL_CLASSES = len(PixelClass)
WALKABLE_CLASSES = (PixelClass.SIDEWALK, PixelClass.CROSSWALK)
# Raster Semantic -> PixelClass of the ground.
_GROUND_CLASS = np.array([PixelClass.ROAD, PixelClass.SIDEWALK, PixelClass.CROSSWALK, PixelClass.VEGETATION,
                          PixelClass.BUILDING, PixelClass.LANE_MARKING], np.int32)
# Primitive category (``_ORDER``) -> PixelClass.
_PRIMITIVE_CLASS = np.array([PixelClass.VEGETATION if n in ("tree", "canopy") else
                             PixelClass.PEDESTRIAN if n == "pedestrian" else PixelClass.OBJECT
                             for n in _ORDER], np.int32)


@functools.partial(jax.jit, static_argnames=("config",))
def render_cameras(world: World, pose, ped_xy, ped_valid,
                   config: CameraConfig = CameraConfig()):
    """Renders the camera rig at ``pose``: (C, H, W, 3) uint8.

    world: one World (vmap for batches); pose (3,) world [x, y, yaw]; ped_xy (P, 2) m
    pedestrian centres; ped_valid (P,) bool.
    """
    return _render(world, pose, ped_xy, ped_valid, config, labels=False)[0]


@functools.partial(jax.jit, static_argnames=("config",))
def render_labelled(world: World, pose, ped_xy, ped_valid,
                    config: CameraConfig = CameraConfig()):
    """The RGB frames of ``render_cameras`` (bit for bit) and their privileged labels, in one pass.

    Returns ``(images (C, H, W, 3) uint8, pixel_class (C, H, W) int32 PixelClass,
    depth (C, H, W) float32)``. Depth is the horizontal distance (m) from the camera to the
    surface the pixel shows, measured along the pixel's column ray: exact for the ground
    (camera height / tan of the pixel's depression) and façades; for objects and pedestrians,
    the distance at which the column ray enters the primitive. Sky pixels get ``max_range_m``.
    """
    return _render(world, pose, ped_xy, ped_valid, config, labels=True)


def _render(world: World, pose, ped_xy, ped_valid, config: CameraConfig, labels: bool):
    """(images, pixel_class, depth) with ``labels``, else (images,); see ``render_labelled``."""
    pose = jnp.asarray(pose, jnp.float32)
    ped_xy = jnp.asarray(ped_xy, jnp.float32)
    ped_valid = jnp.asarray(ped_valid, bool)
    _validate(world, pose, ped_xy, ped_valid)
    col_angle, slope_np = _pixel_geometry(config)
    slope = jnp.asarray(slope_np)                                          # (H, W)
    h = config.camera_height_m
    origin = pose[:2]
    # Column directions from one sine/cosine of the yaw (static column angles).
    c, sn = jnp.cos(pose[2]), jnp.sin(pose[2])
    cos_a = np.cos(np.asarray(config.azimuths)[:, None] + col_angle[None, :]).astype(np.float32)
    sin_a = np.sin(np.asarray(config.azimuths)[:, None] + col_angle[None, :]).astype(np.float32)
    dirs = jnp.stack([c * cos_a - sn * sin_a, sn * cos_a + c * sin_a], -1)   # (C, W, 2)
    horizon_row = int(np.argmax(slope_np[:, 0] < 0))

    t_wall, facade, along, x_face = _march_walls(world, origin, dirs, config)
    layers = _column_layers(_visible_primitives(world, origin, ped_xy, ped_valid, config),
                            origin, dirs, t_wall, config)

    # Per-column palette: façade, window glass, then 5 colours per hit layer. Every pixel
    # picks one entry (or falls through to ground/sky) as one packed uint32, so that XLA's
    # fused per-pixel loops do integer work once per pixel, not once per channel.
    face = jnp.where(x_face, 0.82, 1.0)[..., None]
    wall_fog = _fog(t_wall, config)[..., None]
    glass = (0.35 * facade + jnp.array([40.0, 52.0, 70.0])) * face
    palette = [_fogged(facade * face, wall_fog)[..., None, :],
               _fogged(glass, wall_fog)[..., None, :]]
    palette += [_layer_palette(layer, _fog(layer["t0"], config)) for layer in layers]
    palette = _pack(jnp.concatenate(palette, -2)).astype(jnp.float32)     # (C, W, E), exact

    # Per-column thresholds on the pixel slope (dz per metre along the ray).
    far = 1e6                                                              # finite "no wall"
    wall_t = jnp.where(jnp.isfinite(t_wall), t_wall, far)
    window = (jnp.mod(along / 3.0, 1.0) > 0.28) & (jnp.mod(along / 3.0, 1.0) < 0.72)
    features = [palette, dirs, jnp.stack([
        wall_t, jnp.where(jnp.isfinite(t_wall), -h / wall_t, far),
        (_building_height(facade) - h) / wall_t,
        window.astype(jnp.float32)], -1)]
    for layer in layers:
        t0, t1, z0, z1 = layer["t0"], layer["t1"], layer["z0"], layer["z1"]
        limits = jnp.asarray(BAND_LIMITS)[layer["category"]]
        lo = jnp.where(z0 <= h, (z0 - h) / t0, (z0 - h) / t1)
        hi = jnp.where(z1 >= h, (z1 - h) / t0, (z1 - h) / t1)
        lo = jnp.where(layer["ok"], lo, far)                                # never covered
        features.append(jnp.stack([lo, hi, (limits[..., 0] - h) / t0, (limits[..., 1] - h) / t0,
                                   (z1 - h) / t0, (z0 - h) / t0], -1))
    if labels:
        features += [jnp.stack([jnp.asarray(_PRIMITIVE_CLASS)[layer["category"]].astype(jnp.float32),
                                layer["t0"]], -1) for layer in layers]
    features = jnp.concatenate(features, -1)
    # Per-column values computed once (not inside every pixel's loop), feature-major.
    features = jnp.moveaxis(_identity_copy(features), -1, 0)[:, :, None]   # (n, C, 1, W)
    e = palette.shape[-1]
    colour_of = lambda k: features[k].astype(jnp.uint32)  # noqa: E731
    dirs_m = jnp.stack([features[e, :, 0], features[e + 1, :, 0]], -1)
    wall_t, wall_lo, wall_hi, window = (features[e + 2 + k] for k in range(4))

    # Each surface offers (priority << 24 | colour); nearer surfaces have higher priority and
    # a max over them composites the pixel.
    s = slope[None]                                                        # (1, H, W)
    up = np.clip(slope_np[:horizon_row] * 2.0, 0.0, 1.0)[..., None]
    sky = pack_rgb(HORIZON + (SKY_ZENITH - HORIZON) * up)                  # (Hs, W)
    ground_dist = np.minimum(h / np.maximum(-slope_np[horizon_row:], 1e-6), config.max_range_m)
    ground_fog = _fog_weight(ground_dist, config.max_range_m)
    ground = _identity_copy(_ground(world, origin, dirs_m, jnp.asarray(ground_dist, jnp.float32))
                            .astype(jnp.float32)).astype(jnp.uint32)
    ground = _blend_packed(ground, jnp.uint32(pack_rgb(HORIZON)),
                           jnp.asarray(ground_fog, jnp.float32))
    background = jnp.concatenate([jnp.broadcast_to(jnp.asarray(sky), (ground.shape[0],)
                                                   + sky.shape), ground], 1)
    candidates = [background]
    wall = (s >= wall_lo) & (s <= wall_hi)
    floor_phase = jnp.mod((h + s * wall_t) / 3.0, 1.0)
    glass_px = (window > 0.5) & (floor_phase > 0.35) & (floor_phase < 0.8) & (s * wall_t > -0.4)
    candidates.append(jnp.where(wall, jnp.where(glass_px, colour_of(1), colour_of(0))
                                | jnp.uint32(1 << 24), 0))
    for number in reversed(range(len(layers))):
        lo, hi, band1, band2, top, bottom = (features[e + 6 + 6 * number + k]
                                             for k in range(6))
        k = 2 + 5 * number
        colour = jnp.where(s >= band2, colour_of(k + 2),
                           jnp.where(s >= band1, colour_of(k + 1), colour_of(k)))
        colour = jnp.where(s > top, colour_of(k + 3), jnp.where(s < bottom, colour_of(k + 4),
                                                                colour))
        priority = jnp.uint32((len(layers) + 1 - number) << 24)
        candidates.append(jnp.where((s >= lo) & (s <= hi), colour | priority, 0))
    packed = functools.reduce(jnp.maximum, candidates)
    images = jax.lax.bitcast_convert_type(packed & 0xFFFFFF, jnp.uint8)[..., :3]
    if not labels:
        return (images,)
    # The surface that won the composite (its priority) names the pixel's class and depth.
    winner = (packed >> 24).astype(jnp.int32)                               # (C, H, W)
    ground_class = _ground_class(world, origin, dirs_m, jnp.asarray(ground_dist, jnp.float32))
    sky_rows = jnp.full((ground_class.shape[0], horizon_row, config.width), PixelClass.SKY, jnp.int32)
    pixel_class = jnp.concatenate([sky_rows, ground_class], 1)
    depth = jnp.broadcast_to(jnp.asarray(np.concatenate(
        [np.full((horizon_row, config.width), config.max_range_m, np.float32), ground_dist], 0)),
        pixel_class.shape)
    depth = jnp.where(pixel_class == PixelClass.SKY, config.max_range_m, depth)
    pixel_class = jnp.where(winner == 1, PixelClass.BUILDING, pixel_class)
    depth = jnp.where(winner == 1, wall_t, depth)
    label_features = features[e + 6 + 6 * len(layers):]
    for number in range(len(layers)):
        won = winner == len(layers) + 1 - number
        pixel_class = jnp.where(won, label_features[2 * number].astype(jnp.int32), pixel_class)
        depth = jnp.where(won, label_features[2 * number + 1], depth)
    return images, pixel_class, jnp.minimum(depth, config.max_range_m)
