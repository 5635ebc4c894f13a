"""Collect simulator episodes into an episode dataset, each step labelled with the expert's timed trajectory.

    python -m urbanvla_jax.data.collect --task pointnav|socialnav --split train --episodes N \
        --out DIR [--policy expert|noisy_expert|drifting_expert|route_follower|checkpoint:RUN|bundle:DIR]
        [--workers W] [--seed S] [--batch B] \
        [--image-size PX] [--route-noise sim|app] [--max-steps K] [--gnss-noise M]

Episodes are simulated B at a time (vmapped env and expert). Episode i always has seed
`seed * 100_000 + i` and is always simulated in the same batch slot group (i // B, padded to
B), so reruns with the same arguments give the same bytes, and an interrupted collection resumes
by skipping the committed episodes. Each episode is committed on its own (atomic rename), and
the manifest is rebuilt from the committed shards at the end; until then the dataset reads as
incomplete.

The label of every step, whatever drove into it, is where the privileged expert would be over
the next N decisions (``expert.continuation``: a branch of the simulation from that step's state,
physics only); for the clean expert that is its recorded future, which is used as it is. Every
step also stores the privileged scene features (``sim.scene``: where the walkway is, the nearest
objects and pedestrians). `noisy_expert` executes a perturbed expert trajectory (a random
lateral swerve and heading error on a fraction of the decisions), so the labels show recoveries
and RFT data holds collisions and deviations. `drifting_expert` hands the wheel, for random
stretches of decisions, to the blind route follower (`sim.route_follower`), which drifts along the
nav-app route's offset exactly as a policy that trusts the roadbook does: states where the
roadbook says "you are on the route" and only the cameras show that the sidewalk is elsewhere
(DAgger's aggregation, with the blind follower standing in for the learner's failure mode).
`checkpoint:RUN` / `bundle:DIR` execute a trained policy (the newest checkpoint of training run
RUN, or an exported bundle; `urbanvla_jax.policy.registry`): DAgger with the learner, and the
simulator analogue of the paper's annotated real deployments for RFT.
"""
from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import functools
import hashlib
import json
import multiprocessing
import os
import shutil
import sys
import time
from collections.abc import Sequence

import jax
import numpy as np
from tqdm import tqdm

from urbanvla_jax import cli, geometry
from urbanvla_jax.data import episodes as E
from urbanvla_jax.policy import registry
from urbanvla_jax.sim import env as env_lib
from urbanvla_jax.sim import expert as expert_lib
from urbanvla_jax.sim import render as render_lib
from urbanvla_jax.sim import rollout as rollout_lib
from urbanvla_jax.sim import route_follower
from urbanvla_jax.sim import scene as scene_lib
from urbanvla_jax.sim import walkway as walkway_lib

# Behaviours simulated here (they need the expert's plan or the env's feedback); every other
# policy of the registry (route_follower, checkpoint:RUN, bundle:DIR) drives as it is.
SIM_BEHAVIOURS = ("expert", "noisy_expert", "drifting_expert")
POLICIES = registry.POLICIES + ("drifting_expert",)
SEED_STRIDE = 100_000


@dataclasses.dataclass(frozen=True)
class CollectConfig:
    """What to collect.

    perturb_prob: fraction of noisy_expert decisions that are perturbed; perturb_lateral_m /
    perturb_yaw_rad: std of the swerve (lateral offset of waypoint 1, the executed one, metres)
    and of the heading error (radians) of a perturbed decision (``expert.perturb_plan``).
    drift_prob: chance per expert decision of a drifting_expert episode to start a drift (the
    route follower drives); drift_steps: mean length of a drift, decisions (geometric); a drift
    also ends once the agent is drift_max_m from the reference route (inside the 5 m corridor,
    so the episode goes on and the expert's recovery is recorded).
    max_steps: cap on decisions per episode (0: the env's horizon).
    render: False stores blank images (fast collection for tests and image-free RFT statistics).
    """
    task: str = "pointnav"
    split: str = "train"
    episodes: int = 8
    out: str = ""
    policy: str = "expert"
    workers: int = 1
    seed: int = 0
    batch_size: int = 8
    image_size: int = 64
    route_noise: str = "app"
    gnss_noise_m: float = 0.0
    gnss_yaw_noise_rad: float = 0.0
    max_steps: int = 0
    num_waypoints: int = 8
    perturb_prob: float = 0.3
    perturb_lateral_m: float = 0.6
    perturb_yaw_rad: float = 0.3
    drift_prob: float = 0.15
    drift_steps: float = 8.0
    drift_max_m: float = 3.5
    render: bool = True

    def __post_init__(self):
        registry.check_spec(self.policy, extra=("drifting_expert",))
        for name in ("episodes", "workers", "batch_size", "image_size", "num_waypoints"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected >= 1, got {getattr(self, name)}")
        if not self.out:
            raise ValueError("out: expected an output directory, got ''")
        if not 0.0 <= self.drift_prob <= 1.0:
            raise ValueError(f"drift_prob: expected in [0, 1], got {self.drift_prob}")
        if not self.drift_steps >= 1.0 or not self.drift_max_m > 0.0:
            raise ValueError(f"drift_steps, drift_max_m: expected >= 1 decision and > 0 m, got "
                             f"{self.drift_steps}, {self.drift_max_m}")

    def episode_seed(self, index: int) -> int:
        return self.seed * SEED_STRIDE + index


def env_config(config: CollectConfig) -> env_lib.EnvConfig:
    camera = render_lib.CameraConfig(height=config.image_size, width=config.image_size)
    return env_lib.EnvConfig(task=config.task, split=config.split, route_noise=config.route_noise,
                             gnss_noise_m=config.gnss_noise_m, gnss_yaw_noise_rad=config.gnss_yaw_noise_rad,
                             camera=camera, render=config.render)


def dataset_info(config: CollectConfig) -> E.DatasetInfo:
    cam = env_config(config).camera
    cameras = tuple(E.CameraInfo(n, float(a), cam.height, cam.width, cam.hfov_deg)
                    for n, a in zip(cam.names, cam.azimuths))
    return E.DatasetInfo(source="sim", split=config.split, task=config.task, cameras=cameras,
                         decision_dt_s=0.5, num_waypoints=config.num_waypoints, image_codec="png",
                         attributes={"collect": dataclasses.asdict(config)})


@functools.lru_cache(maxsize=4)
def _expert(num_waypoints: int) -> expert_lib.ExpertPolicy:
    """One expert per waypoint count, so its jit-compiled planner is reused across groups."""
    return expert_lib.ExpertPolicy(num_waypoints=num_waypoints)


@functools.lru_cache(maxsize=4)
def _route_follower(num_waypoints: int) -> route_follower.RouteFollower:
    """One route follower per waypoint count (its jit reused across groups), for drifting_expert."""
    return route_follower.RouteFollower(num_waypoints=num_waypoints)


@functools.lru_cache(maxsize=2)
def _driving_policy(spec: str, num_waypoints: int):
    """The registry's policy ``spec``, made once per process (its jit is reused across groups)."""
    return registry.make_policy(spec, num_waypoints=num_waypoints)


def behaviour_policy(config: CollectConfig):
    """The policy that drives a collection (``config.policy``): the expert, the noisy or drifting
    expert of the config's settings, or a registry policy as it is."""
    expert = _expert(config.num_waypoints)
    if config.policy == "expert":
        return expert
    if config.policy == "noisy_expert":
        return expert_lib.NoisyExpertPolicy(prob=config.perturb_prob, lateral_m=config.perturb_lateral_m,
                                            yaw_rad=config.perturb_yaw_rad, seed=config.seed, expert=expert)
    if config.policy == "drifting_expert":
        return expert_lib.DriftingExpertPolicy(expert, _route_follower(config.num_waypoints),
                                               prob=config.drift_prob, mean_steps=config.drift_steps,
                                               max_m=config.drift_max_m, seed=config.seed)
    return _driving_policy(config.policy, config.num_waypoints)


def branches_needed(config: CollectConfig, t: int, limit: int) -> bool:
    """Whether decision ``t`` of a group whose episodes end by decision ``limit`` needs a branch
    for its label: always, unless the clean expert drives (its recorded future is the branch),
    whose last decisions still do (the future past ``limit`` was not recorded)."""
    return config.policy != "expert" or t + config.num_waypoints > limit


def timed_labels(poses: np.ndarray, branches: dict[int, np.ndarray], num_waypoints: int) -> np.ndarray:
    """Labels (T, N, 3) egocentric of an episode's steps: poses (T + 1, 3) world, the pose at each
    step and after the last; ``branches`` {step: (N, 3) world poses of the expert's continuation}.
    A step without a branch takes its recorded future, held at the last pose (a finished episode
    stands)."""
    steps = len(poses) - 1
    ahead = np.minimum(np.arange(steps)[:, None] + np.arange(1, num_waypoints + 1)[None], steps)
    future = poses[ahead]
    for t, branch in branches.items():
        if t < steps:
            future[t] = branch
    return geometry.world_to_ego_poses(future, poses[:steps]).astype(np.float32)


def _trimmed(route: np.ndarray, length: int | None = None) -> np.ndarray:
    """Drop the padding (repeats of the end point) of a fixed-size env route."""
    route = np.asarray(route, np.float64)[:length]
    moved = np.any(np.abs(np.diff(route, axis=0)) > 0, axis=1)
    last = int(np.flatnonzero(moved)[-1]) + 2 if moved.any() else 1
    return route[:last]


def rollout_group(config: CollectConfig, indices: list[int], on_step=None, *,
                  privileged: bool = False, labelled: bool = True) -> list[dict]:
    """Simulate the episodes `indices` (one batch group, ``sim.rollout.run`` with
    ``behaviour_policy``) and return, per episode, its steps, routes and meta. Each step's label is
    the expert's continuation from it (``timed_labels``, ``expert.continuation``), its action the
    timed trajectory the behaviour drove (its recorded poses 1..N decisions on: what was executed,
    for RFT) and its ``scene`` the privileged scene features (``sim.scene``). on_step(n) is called after every
    decision with the number of episode steps it recorded (progress reporting).
    privileged=True adds "pedestrians": per step (ped_xy (P, 2), ped_valid (P,)) and "world"
    (the episode's world.World as numpy), for questions about the scene. labelled=False skips the
    branches (every step's label is then its recorded future), for uses that read no labels."""
    group = list(indices) + [indices[0]] * (config.batch_size - len(indices))   # fixed batch shape
    seeds = [config.episode_seed(i) for i in group]
    policy = behaviour_policy(config)
    expert = _expert(config.num_waypoints)
    steps = [[] for _ in group]
    peds = [[] for _ in group]
    branches = [{} for _ in group]

    def branch(rollout: rollout_lib.Rollout) -> None:
        limit = min(rollout.horizon, config.max_steps) if config.max_steps else rollout.horizon
        limit = min(limit, int(np.min(np.asarray(rollout.params.time_limit))))
        if labelled and branches_needed(config, rollout.t, limit):
            poses = expert.continuations(rollout.params, rollout.state)
            for b in np.flatnonzero(~rollout.ended):
                branches[b][rollout.t] = poses[b]

    def record(rollout: rollout_lib.Rollout, decision: rollout_lib.Decision) -> None:
        o, rewards = jax.tree.map(np.asarray, decision.observation), decision.rewards
        for b in np.flatnonzero(decision.running):
            steps[b].append(E.StepRecord(
                images=o.images[b], pose=o.pose[b], gnss_pose=o.gnss_pose[b],
                reference_route_id=E.route_id(group[b], "reference"), nav_route_id=E.route_id(group[b], "nav"),
                action=decision.action[b], expert_trajectory=decision.action[b],
                reward_terms=E.RewardTerms(float(rewards["completion"][b]), bool(rewards["collision"][b] > 0),
                                           bool(rewards["deviation"][b] > 0)),
                done=bool(decision.done[b]), time_s=0.5 * decision.t))
            peds[b].append((o.privileged.ped_xy[b], o.privileged.ped_velocity[b], o.privileged.ped_valid[b]))
        if on_step is not None:
            on_step(int(decision.running[:len(indices)].sum()))

    rollout = rollout_lib.run(env_config(config), seeds, policy, max_steps=config.max_steps, on_decision=record,
                              before_decision=branch)
    p = jax.tree.map(np.asarray, rollout.params)
    final_pose = np.asarray(rollout.state.pose)
    out = []
    for b, index in enumerate(indices):
        outcome = rollout.outcome(b)
        world = jax.tree.map(lambda a, b=b: a[b], p.world)
        reference = _trimmed(p.reference_route[b])
        poses = np.stack([s.pose for s in steps[b]] + [final_pose[b]]).astype(np.float64)
        labels = timed_labels(poses, branches[b], config.num_waypoints)
        executed = timed_labels(poses, {}, config.num_waypoints)
        ped_xy, ped_velocity, ped_valid = (np.stack(x) for x in zip(*peds[b]))
        scene = scene_lib.scene_features(world, walkway_lib.ReferenceRoute.create(reference), poses[:-1],
                                         ped_xy, ped_velocity, ped_valid)
        episode_steps = [dataclasses.replace(s, action=executed[t], expert_trajectory=labels[t], scene=scene[t])
                         for t, s in enumerate(steps[b])]
        meta = {"seed": outcome["seed"], "task": config.task, "split": config.split, "policy": config.policy,
                "steps": outcome["steps"], "reached_goal": outcome["reached_goal"],
                "out_of_corridor": outcome["out_of_corridor"], "route_completion": outcome["route_completion"],
                "reference_length_m": outcome["reference_length_m"],
                "driven_m": outcome["driven_length_m"],               # the stored name (schema 1)
                "contact_steps": outcome["contact_steps"], "nav_noise_m": outcome["nav_noise_m"],
                "success": outcome["success"],
                "truncated": not episode_steps[-1].done}               # stopped by max_steps: no terminal state
        routes = {E.route_id(index, "reference"): reference,
                  E.route_id(index, "nav"): _trimmed(p.nav_route[b], int(p.nav_route_len[b]))}
        out.append({"index": index, "steps": episode_steps, "routes": routes, "meta": meta})
        if privileged:
            out[-1]["pedestrians"] = [(xy, valid) for xy, _, valid in peds[b]]
            out[-1]["world"] = world
    return out


def _collect_group(config: CollectConfig, indices: list[int], skip: list[int],
                   on_step=None) -> tuple[int, int]:
    """Worker: simulate a group and commit its episodes not in `skip`; (episodes, steps) written."""
    writer = E.DatasetWriter(config.out, dataset_info(config))
    written = steps = 0
    for episode in rollout_group(config, indices, on_step):
        if episode["index"] in skip:
            continue
        writer.write_episode(episode["index"], episode["steps"], episode["routes"], episode["meta"])
        written, steps = written + 1, steps + len(episode["steps"])
    return written, steps


def groups(config: CollectConfig) -> list[list[int]]:
    b = config.batch_size
    return [list(range(s, min(s + b, config.episodes))) for s in range(0, config.episodes, b)]


SETTINGS = "collect.json"
# CollectConfig fields that do not change what an episode holds: a collection may resume with others.
NOT_CONTENT = ("out", "workers", "episodes")


def _settings(config: CollectConfig) -> dict:
    """What shapes a collection's content: the config's fields (but ``NOT_CONTENT``), the
    simulator's version and the dataset schema."""
    return {**{k: v for k, v in dataclasses.asdict(config).items() if k not in NOT_CONTENT},
            "sim_version": env_lib.SIM_VERSION, "schema_version": E.SCHEMA_VERSION}


def claim(config: CollectConfig, *, overwrite: bool = False, keyed: bool = False) -> None:
    """Makes ``config.out`` this collection's: a new or empty folder, or a collection with the same
    settings (resumed). A folder with a collection of other settings, or anything else, is a
    ``ValueError`` naming the differences, unless ``overwrite`` (its contents are then removed).
    ``keyed``: the folder's name is the settings' digest (``cached``), so an episode folder written
    before settings files existed is this collection too."""
    root = config.out
    settings_path = os.path.join(root, SETTINGS)
    if os.path.isdir(root) and os.listdir(root):
        problem = None
        if os.path.isfile(settings_path):
            stored = E.load_json(settings_path, "collection settings")
            now = json.loads(json.dumps(_settings(config)))
            differ = [f"{k}: stored {stored.get(k)!r}, now {now.get(k)!r}" for k in sorted(set(stored) | set(now))
                      if stored.get(k) != now.get(k)]
            if differ:
                problem = f"holds a collection with other settings ({'; '.join(differ)})"
        elif not (keyed and os.path.isdir(os.path.join(root, E.SHARDS))):
            problem = "is not empty and holds no collection of this project"
        if problem is not None:
            if not overwrite:
                raise ValueError(f"out: {root} {problem}; use a new --out, or --overwrite to replace it")
            shutil.rmtree(root)
    os.makedirs(root, exist_ok=True)
    if not os.path.isfile(settings_path):
        E.atomic_write_json(settings_path, _settings(config))


def collect(config: CollectConfig, *, progress: bool = True, overwrite: bool = False, keyed: bool = False) -> dict:
    """Collect (or finish collecting) the dataset; returns its manifest. ``overwrite``: replace a
    folder holding anything else (see ``claim``)."""
    claim(config, overwrite=overwrite, keyed=keyed)
    writer = E.DatasetWriter(config.out, dataset_info(config))
    writer.invalidate()
    todo = []
    for group in groups(config):
        done = [i for i in group if writer.has_episode(i)]
        if len(done) < len(group):
            todo.append((group, done))
    remaining = sum(len(g) - len(d) for g, d in todo)
    bar = tqdm(total=config.episodes, initial=config.episodes - remaining, unit="ep",
               desc=f"collect {config.task}/{config.split}", disable=not progress)
    start, total_steps = time.perf_counter(), 0

    def rate(steps):
        nonlocal total_steps
        total_steps += steps
        bar.set_postfix(steps_per_s=f"{total_steps / (time.perf_counter() - start):.1f}")

    def report(written, steps):
        bar.update(written)
        rate(steps)

    if config.workers == 1:                                # live steps/s, decision by decision
        for group, done in todo:
            written, _ = _collect_group(config, group, done, on_step=rate)
            bar.update(written)
    else:
        ctx = multiprocessing.get_context("spawn")        # JAX is not fork-safe
        with concurrent.futures.ProcessPoolExecutor(config.workers, mp_context=ctx) as pool:
            futures = [pool.submit(_collect_group, config, g, d) for g, d in todo]
            for future in concurrent.futures.as_completed(futures):
                report(*future.result())
    bar.close()

    def rates(ds: E.Dataset) -> dict:
        metas = [e["meta"] for e in ds.episodes]
        return {"success_rate": float(np.mean([m["success"] for m in metas])),
                "route_completion_mean": float(np.mean([m["route_completion"] for m in metas]))}

    return writer.finalize(expected_episodes=config.episodes, statistics_fn=rates)


def cache_key(config: CollectConfig) -> str:
    """A directory name that identifies everything that shapes the collected data (not `out`,
    `workers`; the simulator's version included)."""
    fields = {k: v for k, v in dataclasses.asdict(config).items() if k not in ("out", "workers")}
    fields["sim_version"] = env_lib.SIM_VERSION
    digest = hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:10]
    policy = config.policy.split(":", 1)[0]                # the run's path is in the digest
    return f"{config.task}_{config.split}_{policy}_{config.episodes}ep_{digest}"


def cached(config: CollectConfig, cache_dir: str, *, progress: bool = True, identity: str = "") -> str:
    """The dataset for `config` (its `out` ignored) under cache_dir: reused when complete, else
    collected (resuming whatever an earlier interrupted run committed). Returns its directory.
    `identity`: appended to the folder name, for what the config does not pin (the params of a
    learned policy at a `checkpoint:` path)."""
    root = os.path.join(os.path.expanduser(cache_dir), cache_key(config) + (f"_{identity}" if identity else ""))
    if not os.path.exists(os.path.join(root, E.MANIFEST)):
        collect(dataclasses.replace(config, out=root), progress=progress, keyed=True)
    return root


PROG = "python -m urbanvla_jax.data.collect"


def main(argv: Sequence[str] | None = None) -> int:
    """Exit status 0; 2 for a bad argument; 1 for an ``--out`` that cannot take this collection or
    a policy that cannot be loaded, one line naming it (``cli.run``)."""
    return cli.run(_collect, argv, prog=PROG)


def _collect(argv: Sequence[str] | None) -> int:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    parser.add_argument("--task", choices=env_lib.TASKS, default="pointnav")
    parser.add_argument("--split", choices=env_lib.SPLITS, default="train")
    parser.add_argument("--episodes", type=cli.positive_int, required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--policy", default="expert", help=" | ".join(POLICIES))
    parser.add_argument("--workers", type=cli.positive_int, default=1)
    parser.add_argument("--seed", type=cli.non_negative_int, default=0)
    parser.add_argument("--batch", type=cli.positive_int, default=8, help="episodes simulated at once")
    parser.add_argument("--image-size", type=cli.positive_int, default=64, help="camera height = width, px")
    parser.add_argument("--route-noise", choices=env_lib.ROUTE_NOISES, default="app")
    parser.add_argument("--max-steps", type=cli.non_negative_int, default=0,
                        help="decisions per episode cap (0: horizon)")
    parser.add_argument("--gnss-noise", type=cli.non_negative_float, default=0.0,
                        help="std of GNSS position noise, metres")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an --out holding anything but this collection (its contents are removed)")
    args = parser.parse_args(argv)
    if not args.out:
        parser.error("--out: expected an output directory, got ''")
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        parser.error(f"--out: {args.out} is a file; expected a directory (new, or holding this collection)")
    try:
        registry.check_spec(args.policy, field="--policy", extra=("drifting_expert",))
    except ValueError as e:
        parser.error(str(e))
    try:
        render_lib.CameraConfig(height=args.image_size, width=args.image_size)
    except ValueError as e:
        parser.error(f"--image-size: {e}")
    manifest = collect(CollectConfig(task=args.task, split=args.split, episodes=args.episodes, out=args.out,
                                     policy=args.policy, workers=args.workers, seed=args.seed,
                                     batch_size=args.batch, image_size=args.image_size,
                                     route_noise=args.route_noise, max_steps=args.max_steps,
                                     gnss_noise_m=args.gnss_noise), overwrite=args.overwrite)
    st = manifest["statistics"]
    print(f"{manifest['num_episodes']} episodes, {manifest['num_steps']} steps in {args.out}: "
          f"success {st['success_rate']:.2f}, collision rate {st['collision_rate']:.3f}, "
          f"deviation rate {st['deviation_rate']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
