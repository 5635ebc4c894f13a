"""Pictures and videos of simulator scenes: bird's-eye maps and labelled camera mosaics.

Bird's-eye images put north up: world (x, y) maps to pixel column (x - origin_x) / res and
row Hr - (y - origin_y) / res, scaled to the requested size.
"""
from __future__ import annotations

import math
import os
from collections.abc import Sequence

import cv2
import numpy as np

from urbanvla_jax.sim.world import BOX, OBJECT_CATEGORIES, SEMANTIC_RGB, Semantic, World, unpack_rgb

AGENT_LENGTH_M, AGENT_WIDTH_M = 1.5, 1.0
# RGB per object category (index = category id).
OBJECT_RGB = np.array([(40, 120, 40), (110, 110, 118), (200, 40, 34), (140, 92, 54),
                       (70, 140, 60), (40, 80, 56), (245, 120, 28), (60, 60, 66),
                       (40, 84, 186), (180, 180, 186)], np.uint8)
REFERENCE_RGB = (30, 200, 60)
NAV_RGB = (255, 150, 0)
DRIVEN_RGB = (230, 30, 30)
PEDESTRIAN_RGB = (210, 40, 200)
AGENT_RGB = (20, 20, 230)


def map_colours(world: World) -> np.ndarray:
    """Map raster colours (Hr, Wr, 3) uint8, rows as stored (row 0 = south)."""
    semantic = np.asarray(world.semantic)
    if world.ground_rgb is not None:
        rgb = unpack_rgb(world.ground_rgb)
    else:
        rgb = SEMANTIC_RGB[semantic]
    building = semantic == Semantic.BUILDING
    rgb = rgb.copy()
    rgb[building] = (np.asarray(world.facade_color)[building] * 0.7).astype(np.uint8)
    return rgb


class _Projector:
    """World metres -> bird's-eye pixels."""

    def __init__(self, world: World, scale: float):
        self.origin = np.asarray(world.origin, np.float64)
        self.res = float(world.resolution)
        self.rows = world.semantic.shape[0]
        self.scale = scale

    def __call__(self, xy) -> np.ndarray:
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        col = (xy[:, 0] - self.origin[0]) / self.res * self.scale
        row = (self.rows - (xy[:, 1] - self.origin[1]) / self.res) * self.scale
        return np.stack([col, row], -1)

    def metres(self, m: float) -> float:
        return m / self.res * self.scale


def _polyline(img, pts, colour, thickness, dashed=False):
    pts = np.round(pts).astype(np.int32)
    if len(pts) < 2:
        return
    if not dashed:
        cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, colour, thickness, cv2.LINE_AA)
        return
    for k, (a, b) in enumerate(zip(pts[:-1], pts[1:])):
        if k % 2 == 0:
            cv2.line(img, tuple(map(int, a)), tuple(map(int, b)), colour, thickness, cv2.LINE_AA)


def _check_xy(name, value):
    if value is None:
        return None
    value = np.asarray(value, np.float64)
    if value.ndim != 2 or value.shape[-1] != 2:
        raise ValueError(f"{name} must be (N, 2) metres, got shape {value.shape}")
    return value


def birdseye(world: World, *, reference_route=None, nav_route=None, driven_path=None,
             ped_xy=None, agent_pose=None, size_px: int = 512, view=None) -> np.ndarray:
    """Bird's-eye map (H, W, 3) uint8 of one world with routes, pedestrians and the agent.

    reference_route, nav_route, driven_path, ped_xy: (N, 2) metres or None; agent_pose (3,)
    [x, y, yaw] or None; size_px: length of the longer image side; view: optional window
    (x0, y0, x1, y1) metres to crop to (default: the whole raster).
    """
    if world.semantic.ndim != 2:
        raise ValueError(f"world must be a single World, got semantic {world.semantic.shape}")
    if size_px < 16:
        raise ValueError(f"size_px must be >= 16, got {size_px}")
    routes = {name: _check_xy(name, v) for name, v in (
        ("reference_route", reference_route), ("nav_route", nav_route),
        ("driven_path", driven_path), ("ped_xy", ped_xy))}
    hr, wr = world.semantic.shape
    scale = size_px / max(hr, wr)
    base = map_colours(world)[::-1]
    img = cv2.resize(base, (max(1, round(wr * scale)), max(1, round(hr * scale))),
                     interpolation=cv2.INTER_AREA)
    img = np.ascontiguousarray(img)
    project = _Projector(world, scale)

    valid = np.asarray(world.object_valid)
    for xy, size, shape, cat in zip(np.asarray(world.object_xy)[valid],
                                    np.asarray(world.object_size)[valid],
                                    np.asarray(world.object_shape)[valid],
                                    np.asarray(world.object_category)[valid]):
        colour = tuple(int(c) for c in OBJECT_RGB[cat])
        if shape == BOX:
            lo = project(xy - size)[0]
            hi = project(xy + size)[0]
            cv2.rectangle(img, (int(lo[0]), int(hi[1])), (int(hi[0]), int(lo[1])), colour, -1)
        else:
            radius = size[0] * (4.0 if OBJECT_CATEGORIES[cat] == "tree" else 1.0)
            centre = np.round(project(xy)[0]).astype(int)
            cv2.circle(img, tuple(centre), max(1, round(project.metres(radius))), colour, -1,
                       cv2.LINE_AA)

    thickness = max(1, round(size_px / 400))
    if routes["reference_route"] is not None:
        _polyline(img, project(routes["reference_route"]), REFERENCE_RGB, thickness + 1)
    if routes["nav_route"] is not None:
        _polyline(img, project(routes["nav_route"]), NAV_RGB, thickness, dashed=True)
    if routes["driven_path"] is not None:
        _polyline(img, project(routes["driven_path"]), DRIVEN_RGB, thickness)
    if routes["ped_xy"] is not None:
        for centre in np.round(project(routes["ped_xy"])).astype(int):
            cv2.circle(img, tuple(centre), max(2, round(project.metres(0.3))), PEDESTRIAN_RGB,
                       -1, cv2.LINE_AA)
    if agent_pose is not None:
        pose = np.asarray(agent_pose, np.float64).reshape(-1)
        if pose.shape != (3,):
            raise ValueError(f"agent_pose must be (3,) [x, y, yaw], got shape {pose.shape}")
        c, s = math.cos(pose[2]), math.sin(pose[2])
        corners = np.array([[AGENT_LENGTH_M / 2, AGENT_WIDTH_M / 2],
                            [-AGENT_LENGTH_M / 2, AGENT_WIDTH_M / 2],
                            [-AGENT_LENGTH_M / 2, -AGENT_WIDTH_M / 2],
                            [AGENT_LENGTH_M / 2, -AGENT_WIDTH_M / 2]])
        world_corners = pose[:2] + corners @ np.array([[c, s], [-s, c]])
        pts = np.round(project(world_corners)).astype(np.int32)
        cv2.fillPoly(img, [pts], AGENT_RGB, cv2.LINE_AA)
        nose = project(pose[:2] + 1.5 * np.array([c, s]))[0]
        _polyline(img, np.stack([project(pose[:2])[0], nose]), (255, 255, 255), thickness)
    if view is not None:
        x0, y0, x1, y1 = (float(v) for v in view)
        if not (x1 > x0 and y1 > y0):
            raise ValueError(f"view must be (x0, y0, x1, y1) with x1 > x0 and y1 > y0, got {view}")
        (c0, r1), (c1, r0) = np.round(project(np.array([[x0, y0], [x1, y1]]))).astype(int)
        c0, c1 = np.clip([c0, c1], 0, img.shape[1])
        r0, r1 = np.clip([r0, r1], 0, img.shape[0])
        img = img[r0:r1, c0:c1]
        if img.size == 0:
            raise ValueError(f"view {view} lies outside the world")
        scale = size_px / max(img.shape[:2])
        img = cv2.resize(img, (max(1, round(img.shape[1] * scale)),
                               max(1, round(img.shape[0] * scale))),
                         interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    return img


def _label(img, text):
    cv2.putText(img, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                cv2.LINE_AA)


def compose_frame(cameras: np.ndarray, birdseye_img: np.ndarray,
                  names: Sequence[str] = ("front", "left", "right", "rear"),
                  tile_px: int = 192) -> np.ndarray:
    """One RGB frame: the C cameras in a labelled row above the bird's-eye map.

    cameras (C, H, W, 3) uint8; birdseye_img (Hb, Wb, 3) uint8 -> (tile + Hb', C * tile, 3).
    """
    cameras = np.asarray(cameras)
    if cameras.ndim != 4 or cameras.shape[-1] != 3:
        raise ValueError(f"cameras must be (C, H, W, 3), got shape {cameras.shape}")
    if birdseye_img.ndim != 3 or birdseye_img.shape[-1] != 3:
        raise ValueError(f"birdseye_img must be (H, W, 3), got shape {birdseye_img.shape}")
    if len(names) != len(cameras):
        raise ValueError(f"names must have one entry per camera ({len(cameras)}), got {len(names)}")
    c, h, w, _ = cameras.shape
    tile_w = tile_px
    tile_h = max(2, round(tile_px * h / w))
    tiles = []
    for image, name in zip(cameras, names):
        tile = cv2.resize(np.ascontiguousarray(image), (tile_w, tile_h),
                          interpolation=cv2.INTER_NEAREST)
        _label(tile, name)
        tiles.append(tile)
    row = np.concatenate(tiles, 1)
    width = row.shape[1]
    scale = width / birdseye_img.shape[1]
    bird = cv2.resize(np.ascontiguousarray(birdseye_img),
                      (width, max(2, round(birdseye_img.shape[0] * scale))),
                      interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_NEAREST)
    bird = np.ascontiguousarray(bird)
    _label(bird, "map")
    frame = np.concatenate([row, bird], 0)
    # Video codecs want even dimensions.
    return frame[: frame.shape[0] // 2 * 2, : frame.shape[1] // 2 * 2]


def write_episode_video(path: str, camera_frames: Sequence[np.ndarray],
                        birdseye_frames: Sequence[np.ndarray], fps: float = 2,
                        names: Sequence[str] = ("front", "left", "right", "rear")) -> str:
    """Writes an mp4 (mp4v) of an episode: per step the cameras above the bird's-eye map.

    camera_frames: T arrays (C, H, W, 3) uint8; birdseye_frames: T arrays (Hb, Wb, 3) uint8.
    Returns ``path``.
    """
    if len(camera_frames) != len(birdseye_frames) or not camera_frames:
        raise ValueError(f"camera_frames and birdseye_frames must be non-empty and of equal "
                         f"length, got {len(camera_frames)} and {len(birdseye_frames)}")
    if fps <= 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    frames = [compose_frame(c, b, names) for c, b in zip(camera_frames, birdseye_frames)]
    height, width = frames[0].shape[:2]
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (width, height))
    if not writer.isOpened():
        raise ValueError(f"could not open a video writer for {path!r}")
    try:
        for frame in frames:
            if frame.shape[:2] != (height, width):
                frame = cv2.resize(frame, (width, height), interpolation=cv2.INTER_AREA)
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
    return path
