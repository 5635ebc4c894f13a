"""Closed-loop evaluation in the simulator: MetaUrban's SR, SPL / SNS, Cost and RC (Table I).

    python -m urbanvla_jax.evaluate \\
        --policy expert|noisy_expert|route_follower|checkpoint:DIR|bundle:DIR|remote:ws://HOST:PORT \\
        --task pointnav|socialnav --split test|unseen|c_turn --episodes N \\
        [--route-noise sim|app] [--ablate cameras|history|route] [--seed S] [--json OUT] \\
        [--video DIR] [--rerun OUT.rrd] [--batch B]

Episodes are generated with numpy (outside jit), then stepped in batches with the jitted,
vmapped env. `--ablate` takes one input away from the policy, to show how much it carries:
`cameras` (every camera a constant grey frame), `history` (only the newest frame: the history
is cleared before every decision) or `route` (the nav route, hence the roadbook, shifted
sideways by ROUTE_SHIFT_M to the left of the direction of travel). STL's reference time T_ref
is the privileged expert's time on the same episode
(for `--policy expert` its own time; otherwise an extra expert rollout without rendering).
`remote:URL` drives the simulator through a running policy server, one connection per episode
(what a robot fleet does: ``serving.client.RemotePolicy``). `--rerun` writes every episode, decision by
decision, into one Rerun recording (``rerun_log.EvaluationLog``, ``docs/rerun.md``; the ``rerun`` extra).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import tqdm

from urbanvla_jax import cli, rerun_log, viz
from urbanvla_jax.policy import registry
from urbanvla_jax.policy.protocol import Policy, PrivilegedPolicy
from urbanvla_jax.sim import env as env_lib
from urbanvla_jax.sim import expert as expert_lib
from urbanvla_jax.sim import metrics as metrics_lib
from urbanvla_jax.sim import render as render_lib
from urbanvla_jax.sim import rollout as rollout_lib

log = logging.getLogger(__name__)
ABLATIONS = ("none", "cameras", "history", "route")
GREY = 128                 # uint8 value of an ablated camera frame
ROUTE_SHIFT_M = 3.0        # sideways shift of the route under `--ablate route`, metres (left)


def shift_route_sideways(route: np.ndarray, length: int, offset_m: float) -> np.ndarray:
    """A padded route (R, 2) world metres with its first `length` points moved `offset_m` to the
    left of the direction of travel (negative: right); the padding repeats the new end point.

    Each vertex moves along the mean of the unit left normals of its (non-degenerate) segments,
    so a straight route is translated exactly and a corner is offset on both legs.
    """
    route = np.asarray(route, np.float64)
    n = int(length)
    points = route[:n]
    d = np.diff(points, axis=0)
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    keep = norm[:, 0] > 1e-9
    if not keep.any():
        return route.astype(np.float32)
    unit = np.where(keep[:, None], d / np.maximum(norm, 1e-9), 0.0)
    left = np.stack([-unit[:, 1], unit[:, 0]], -1)
    normal = np.zeros_like(points)
    np.add.at(normal, np.arange(n - 1), left)
    np.add.at(normal, np.arange(1, n), left)
    scale = np.linalg.norm(normal, axis=1, keepdims=True)
    normal = np.where(scale > 1e-9, normal / np.maximum(scale, 1e-9), 0.0)
    out = route.copy()
    out[:n] = points + offset_m * normal
    out[n:] = out[n - 1]
    return out.astype(np.float32)


class AblatedPolicy:
    """`policy` seen through one input ablation of ABLATIONS (the `Policy` protocol; binds the
    expert's privileged params through when the wrapped policy takes them, and tells it which
    episodes are over when it takes that: ``sim.rollout``)."""

    def __init__(self, policy: Policy, ablation: str, route_shift_m: float = ROUTE_SHIFT_M):
        if ablation not in ABLATIONS:
            raise ValueError(f"ablate: expected one of {ABLATIONS}, got {ablation!r}")
        self.policy, self.ablation, self.route_shift_m = policy, ablation, float(route_shift_m)
        self._over = None

    def bind(self, params: env_lib.EnvParams) -> None:
        if isinstance(self.policy, PrivilegedPolicy):
            self.policy.bind(params)

    def reset(self, batch_size: int) -> None:
        self.policy.reset(batch_size)
        self._over = None

    def retire(self, over) -> None:
        self._over = np.asarray(over, bool)
        if hasattr(self.policy, "retire"):
            self.policy.retire(over)

    def __call__(self, observation: env_lib.Observation) -> jax.Array:
        if self.ablation == "cameras":
            observation = observation.replace(images=jnp.full_like(observation.images, GREY))
        elif self.ablation == "history":
            self.policy.reset(observation.images.shape[0])
            if self._over is not None and hasattr(self.policy, "retire"):
                self.policy.retire(self._over)       # the reset forgot them with the history
        elif self.ablation == "route":
            routes = np.asarray(observation.nav_route)
            lengths = np.asarray(observation.nav_route_len)
            shifted = np.stack([shift_route_sideways(r, n, self.route_shift_m) for r, n in zip(routes, lengths)])
            observation = observation.replace(nav_route=jnp.asarray(shifted))
        return self.policy(observation)

    def close(self) -> None:
        if hasattr(self.policy, "close"):
            self.policy.close()


def rollout(config: env_lib.EnvConfig, seeds: Sequence[int], policy: Policy, *,
            video_dir: str | None = None, rerun: rerun_log.EvaluationLog | None = None,
            progress: tqdm.tqdm | None = None) -> list[dict]:
    """Runs one batch of episodes to the end (``sim.rollout.run``); returns their outcomes
    (``Rollout.outcome``), with ``video_dir`` writes one mp4 per episode, and logs every decision
    into ``rerun``."""
    video = None
    if video_dir:
        video = dict(frames=[[] for _ in seeds], birdseye=[[] for _ in seeds], paths=[[] for _ in seeds])

    def on_decision(run: rollout_lib.Rollout, decision: rollout_lib.Decision) -> None:
        if video is not None:
            _record_frames(video, run, decision.observation, ~decision.running)
        if rerun is not None:
            rerun.on_decision(run, decision)
        if progress is not None:
            progress.update(int((decision.done & decision.running).sum()))

    run = rollout_lib.run(config, seeds, policy, on_decision=on_decision)
    if video is not None:
        _record_frames(video, run, run.obs, np.zeros(len(seeds), bool))
        for b, seed in enumerate(run.seeds):
            viz.write_episode_video(os.path.join(video_dir, f"episode_{seed:06d}.mp4"),
                                    video["frames"][b], video["birdseye"][b], fps=2)
    return [run.outcome(b) for b in range(len(seeds))]


def _record_frames(video: dict, run: rollout_lib.Rollout, obs: env_lib.Observation, finished: np.ndarray) -> None:
    """Appends the cameras and a bird's-eye map of every running episode to `video` (the agent
    where ``obs`` was taken)."""
    images, poses = np.asarray(obs.images), np.asarray(obs.pose)
    if "params" not in video:
        video["params"] = jax.tree.map(np.asarray, run.params)
    params = video["params"]
    ped_xy, ped_valid = np.asarray(obs.privileged.ped_xy), np.asarray(obs.privileged.ped_valid)
    for b in np.flatnonzero(~finished):
        video["paths"][b].append(poses[b, :2])
        video["frames"][b].append(images[b])
        video["birdseye"][b].append(viz.birdseye(
            jax.tree.map(lambda a, b=b: a[b], params.world), reference_route=params.reference_route[b],
            nav_route=params.nav_route[b][: int(params.nav_route_len[b])],
            driven_path=np.asarray(video["paths"][b]), ped_xy=ped_xy[b][ped_valid[b]],
            agent_pose=poses[b], size_px=256))


def evaluate(config: env_lib.EnvConfig, policy_spec: str, episodes: int, *, seed: int = 0,
             batch: int = 16, video_dir: str | None = None, show_progress: bool = True,
             ablation: str = "none", rerun_path: str | None = None) -> dict:
    """Evaluates a policy over `episodes` episodes (seeds seed .. seed+episodes-1), with one of
    ABLATIONS applied to its inputs; with `rerun_path`, writes the episodes there as a Rerun
    recording (``rerun_log.EvaluationLog``)."""
    if episodes < 1:
        raise ValueError(f"episodes: expected >= 1, got {episodes}")
    if batch < 1:
        raise ValueError(f"batch: expected >= 1, got {batch}")
    if ablation not in ABLATIONS:
        raise ValueError(f"ablate: expected one of {ABLATIONS}, got {ablation!r}")
    if rerun_path:
        rerun_log.require()
    policy = registry.make_policy(policy_spec)
    image_size = [config.camera.height, config.camera.width]
    spec = getattr(policy, "spec", None)
    if spec is not None and list(spec.image_size) != image_size:
        log.warning("%s was trained on %s images; the %s camera frames are resampled to that",
                    policy_spec, "x".join(map(str, spec.image_size)), "x".join(map(str, image_size)))
    if ablation != "none":
        policy = AblatedPolicy(policy, ablation)
    if video_dir:
        os.makedirs(video_dir, exist_ok=True)
    seeds = list(range(seed, seed + episodes))
    chunks = [seeds[i:i + batch] for i in range(0, episodes, batch)]
    records = []
    label = policy_spec if ablation == "none" else f"{policy_spec} -{ablation}"
    rerun = None
    try:
        if rerun_path:
            rerun = rerun_log.EvaluationLog(rerun_path, config, seeds, roadbook_m=rerun_log.roadbook_extent(spec))
        with tqdm.tqdm(total=episodes, desc=f"{label} {config.task}/{config.split}",
                       disable=not show_progress) as bar:
            for chunk in chunks:
                records += rollout(config, chunk, policy, video_dir=video_dir, rerun=rerun, progress=bar)
    finally:
        if rerun is not None:
            rerun.close()
        if hasattr(policy, "close"):
            policy.close()                     # a remote policy's connections
    if policy_spec == "expert":
        expert_steps = [r["steps"] for r in records]
    else:
        blind = dataclasses.replace(config, render=False)
        expert = expert_lib.ExpertPolicy()
        expert_steps = []
        with tqdm.tqdm(total=episodes, desc="expert reference time",
                       disable=not show_progress) as bar:
            for chunk in chunks:
                expert_steps += [r["steps"] for r in rollout(blind, chunk, expert, progress=bar)]
    per_episode = []
    for r, t_ref in zip(records, expert_steps):
        m = metrics_lib.episode_metrics(metrics_lib.EpisodeRecord(
            route_completion=r["route_completion"], out_of_corridor=r["out_of_corridor"],
            driven_length_m=r["driven_length_m"], reference_length_m=r["reference_length_m"],
            steps=max(r["steps"], 1), expert_steps=max(t_ref, 1), contacts=r["contacts"],
            min_pedestrian_distance_m=r["min_pedestrian_distance_m"]))
        per_episode.append({**m, "seed": r["seed"], "steps": r["steps"], "expert_steps": t_ref,
                            "reached_goal": r["reached_goal"], "out_of_corridor": r["out_of_corridor"],
                            "driven_length_m": r["driven_length_m"],
                            "reference_length_m": r["reference_length_m"],
                            "road_steps": r["road_steps"], "invalid_actions": r["invalid_actions"]})
    agg = metrics_lib.aggregate(per_episode)
    return {"policy": policy_spec, "task": config.task, "split": config.split,
            "route_noise": config.route_noise, "ablation": ablation, "seed": seed, "image_size": image_size,
            "episodes": episodes, **agg,
            "per_episode": per_episode}


def format_row(result: dict) -> str:
    """A Table I style row: SR, SPL (PointNav) or SNS (SocialNav), Cost, RC; the ablation's name
    ("none" without) in its own column."""
    second = ("SNS", result["sns"]) if result["task"] == "socialnav" else ("SPL", result["spl"])
    header = f"{'policy':<16} {'task':<10} {'split':<7} {'route':<5} {'ablate':<8} {'N':>4} {'SR':>6} " \
             f"{second[0]:>6} {'Cost':>6} {'RC':>6}"
    row = f"{result['policy']:<16} {result['task']:<10} {result['split']:<7} " \
          f"{result['route_noise']:<5} {result.get('ablation', 'none'):<8} {result['episodes']:>4} " \
          f"{result['sr']:>6.3f} " \
          f"{second[1]:>6.3f} {result['cost']:>6.2f} {result['rc']:>6.3f}"
    return header + "\n" + row


def main(argv: Sequence[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m urbanvla_jax.evaluate", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", required=True, help=" | ".join(registry.POLICIES))
    parser.add_argument("--task", default="pointnav", choices=env_lib.TASKS)
    parser.add_argument("--split", default="test", choices=env_lib.SPLITS)
    parser.add_argument("--episodes", type=cli.positive_int, default=50)
    parser.add_argument("--route-noise", default="sim", choices=env_lib.ROUTE_NOISES)
    parser.add_argument("--ablate", default="none", choices=ABLATIONS,
                        help="take one input away: cameras (grey frames), history (newest frame "
                             f"only), route (shifted {ROUTE_SHIFT_M:g} m sideways)")
    parser.add_argument("--gnss-noise", type=cli.non_negative_float, default=0.0, help="GNSS position noise std, m")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--batch", type=cli.positive_int, default=16)
    parser.add_argument("--image-size", type=cli.positive_int, default=64, help="camera height = width, px")
    parser.add_argument("--json", default=None, help="write the result JSON here")
    parser.add_argument("--video", default=None, help="write one mp4 per episode into this folder")
    parser.add_argument("--rerun", default=None, help="write the episodes as one Rerun recording (.rrd) here")
    args = parser.parse_args(argv)
    try:
        registry.check_spec(args.policy, field="--policy")
    except ValueError as e:
        parser.error(str(e))
    try:
        camera = render_lib.CameraConfig(height=args.image_size, width=args.image_size)
    except ValueError as e:
        parser.error(f"--image-size: {e}")
    if args.json and os.path.isdir(args.json):
        parser.error(f"--json: {args.json} is a directory; expected the path of the result file")
    if args.video and os.path.exists(args.video) and not os.path.isdir(args.video):
        parser.error(f"--video: {args.video} is a file; expected a folder for the episodes' videos")
    if args.rerun and os.path.isdir(args.rerun):
        parser.error(f"--rerun: {args.rerun} is a directory; expected the path of an .rrd file")
    if args.rerun:
        rerun_log.require()
    config = env_lib.EnvConfig(task=args.task, split=args.split, route_noise=args.route_noise,
                               gnss_noise_m=args.gnss_noise, gnss_yaw_noise_rad=0.0, camera=camera)
    result = evaluate(config, args.policy, args.episodes, seed=args.seed, batch=args.batch,
                      video_dir=args.video, ablation=args.ablate, rerun_path=args.rerun)
    print(format_row(result))
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
    return result


if __name__ == "__main__":
    main()
