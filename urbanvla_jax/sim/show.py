"""Writes a picture of a scene: four camera images of a sampled task start above its map; or
the scene as a Rerun recording (``docs/rerun.md``: the city, the route, the roadbook, the robot,
the cameras).

    python -m urbanvla_jax.sim.show --seed 3 --split train --out scene.png
    python -m urbanvla_jax.sim.show --split c_turn --out c_turn.png
    python -m urbanvla_jax.sim.show --split c_turn --rerun c_turn.rrd
"""
from __future__ import annotations

import argparse
import os
import sys

import cv2
import numpy as np

from urbanvla_jax import cli, rerun_log, viz
from urbanvla_jax.sim import world as world_lib
from urbanvla_jax.sim.render import CameraConfig, render_cameras

PROG = "python -m urbanvla_jax.sim.show"


def task_start(seed: int, split: str, *, task_seed: int = 0, image_px: int = 128):
    """(world, start pose (3,) world metres / radians, reference route (M, 2) world metres, the
    cameras' frames (C, H, W, 3) uint8 at the start, the rig) of a task start in world ``seed``
    of ``split`` or a scenario."""
    valid = world_lib.SPLITS + world_lib.SCENARIOS
    if split not in valid:
        raise ValueError(f"split must be one of {valid}, got {split!r}")
    if split in world_lib.SCENARIOS:
        world, _, start_pose, _, route = world_lib.make_scenario(split)
    else:
        world, info = world_lib.generate_world(seed, split)
        start_pose, _, route = world_lib.sample_task(world, info, task_seed)
    camera = CameraConfig(height=image_px, width=image_px)
    images = np.asarray(render_cameras(world, start_pose, np.zeros((0, 2), np.float32),
                                       np.zeros((0,), bool), camera))
    return world, start_pose, route, images, camera


def scene_picture(seed: int, split: str, *, task_seed: int = 0, image_px: int = 128,
                  map_px: int = 768) -> np.ndarray:
    """RGB picture (H, W, 3) uint8 of a task start in world ``seed`` of ``split`` or a scenario."""
    scene = task_start(seed, split, task_seed=task_seed, image_px=image_px)
    return picture(*scene, framed=split in world_lib.SCENARIOS, map_px=map_px)


def picture(world, start_pose, route, images, camera: CameraConfig, *, framed: bool = False,
            map_px: int = 768) -> np.ndarray:
    """RGB picture (H, W, 3) uint8 of a task start (``task_start``): the cameras above the map,
    whole or ``framed`` to 20 m around the route."""
    view = None
    if framed:
        lo, hi = route.min(axis=0) - 20.0, route.max(axis=0) + 20.0
        view = (lo[0], lo[1], hi[0], hi[1])
    bird = viz.birdseye(world, reference_route=route, agent_pose=start_pose, size_px=map_px,
                        view=view)
    return viz.compose_frame(images, bird, camera.names, tile_px=map_px // len(camera.names))


def scene_recording(path: str, name: str, world, start_pose, route, images, camera: CameraConfig) -> str:
    """Writes a task start (``task_start``) as a Rerun recording to ``path``
    (``rerun_log.write_scene``; the nav route is the reference route, as with ``--route-noise
    sim``); returns ``path``."""
    return rerun_log.write_scene(path, name, world=world, start_pose=start_pose, reference_route=route,
                                 nav_route=route, images=images, camera_names=camera.names)


def main(argv=None) -> int:
    """Exit status 0; 2 for a bad argument; 1 (through ``cli.run``) for an output that cannot be
    written or a missing ``rerun`` extra, one line naming it."""
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="world seed within the split")
    parser.add_argument("--split", default="train",
                        help=f"one of {world_lib.SPLITS + world_lib.SCENARIOS}")
    parser.add_argument("--task-seed", type=int, default=0, help="seed of the sampled task")
    parser.add_argument("--image-px", type=int, default=128, help="camera image size")
    parser.add_argument("--out", default=None, help="output PNG path (default scene.png, none with --rerun alone)")
    parser.add_argument("--rerun", default=None, help="write the scene as a Rerun recording (.rrd) here")
    args = parser.parse_args(argv)
    if args.rerun and os.path.isdir(args.rerun):
        parser.error(f"--rerun: {args.rerun} is a directory; expected the path of an .rrd file")
    if args.rerun:
        rerun_log.require()
    out = args.out or (None if args.rerun else "scene.png")
    scene = task_start(args.seed, args.split, task_seed=args.task_seed, image_px=args.image_px)
    if out:
        image = picture(*scene, framed=args.split in world_lib.SCENARIOS)
        if not cv2.imwrite(out, cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
            raise ValueError(f"could not write {out!r}")
        print(f"wrote {out} ({image.shape[1]}x{image.shape[0]})")
    if args.rerun:
        scene_recording(args.rerun, f"{args.split} world {args.seed} task {args.task_seed}", *scene)
        print(f"wrote {args.rerun}")
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main, None, prog=PROG))
