"""Do evaluation, collection and the simulated robot give what an earlier commit gave?

    python bench/rollout_equivalence.py --against d423909 [--episodes 10]

Runs the same probe (this script, with ``PYTHONPATH`` set to the tree) in a checkout of
``--against`` (a temporary git worktree) and in this tree, each in its own process, and compares:
  * ``evaluate`` of the expert, the noisy expert and the route follower on PointNav ``test``,
    nav-app routes, seeds 0 .. episodes-1 in batches of 4: every per-episode metric;
  * ``data.collect`` of 3 episodes (batches of 2, 14 decisions) for each behaviour: the sha256 of
    every file (the manifest without its output path);
  * ``SimRobot`` driven by the route follower, with a stop every 7th decision, on seeds 0 and 1:
    its episode record.
A refactor of the rollout must print "identical" on every row (or bump the dataset version).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

from urbanvla_jax.data import collect
from urbanvla_jax.sim import env as env_lib
from urbanvla_jax.sim import render as render_lib
from urbanvla_jax.sim.route_follower import RouteFollower

try:                                     # the homes of both since the layout of issue 25
    from urbanvla_jax.evaluation.closed_loop import evaluate
    from urbanvla_jax.serving.robot import SimRobot
except ImportError:                      # earlier trees
    from urbanvla_jax.deploy import SimRobot
    from urbanvla_jax.evaluate import evaluate

BEHAVIOURS = ("expert", "noisy_expert", "drifting_expert", "route_follower")
EVALUATED = ("expert", "noisy_expert", "route_follower")


def _digests(root: str) -> dict:
    out = {}
    for folder, _, files in sorted(os.walk(root)):
        for name in sorted(files):
            path = os.path.join(folder, name)
            data = open(path, "rb").read()
            if name == "manifest.json":
                manifest = json.loads(data)
                manifest.get("attributes", {}).get("collect", {}).pop("out", None)
                data = json.dumps(manifest, sort_keys=True).encode()
            out[os.path.relpath(path, root)] = hashlib.sha256(data).hexdigest()
    return out


def probe(out_path: str, episodes: int) -> None:
    result = {}
    camera = render_lib.CameraConfig(height=32, width=32)
    config = env_lib.EnvConfig(task="pointnav", split="test", route_noise="app", camera=camera)
    for policy in EVALUATED:
        run = evaluate(config, policy, episodes, seed=0, batch=4, show_progress=False)
        result[f"evaluate {policy}"] = run["per_episode"]
    root = tempfile.mkdtemp(prefix="rollout_equivalence_")
    for policy in BEHAVIOURS:
        out = os.path.join(root, policy)
        collect.collect(collect.CollectConfig(task="pointnav", split="train", episodes=3, out=out, batch_size=2,
                                              image_size=16, max_steps=14, seed=3, policy=policy, drift_prob=0.5),
                        progress=False)
        result[f"collect {policy}"] = _digests(out)
    small = env_lib.EnvConfig(task="pointnav", split="test", route_noise="app",
                              camera=render_lib.CameraConfig(height=16, width=16))
    for seed in (0, 1):
        robot, follower = SimRobot(small, seed), RouteFollower()
        follower.reset(1)
        for decision in range(25):
            if robot.done:
                break
            if decision % 7 == 3:
                robot.stop("probe")
            elif hasattr(robot, "advance"):  # a SimRobot that holds commands until advanced
                robot.command(np.asarray(follower(robot.obs))[0], 0.75)
            else:
                robot.command(np.asarray(follower(robot.obs))[0])
            if hasattr(robot, "advance"):
                robot.advance()
        record = robot.record()
        keep = ("seed", "steps", "route_completion", "out_of_corridor", "reached_goal", "driven_length_m",
                "reference_length_m", "contacts", "road_steps", "min_pedestrian_distance_m", "invalid_actions")
        result[f"sim robot {seed}"] = {k: np.asarray(record[k]).tolist() for k in keep}
    with open(out_path, "w") as f:
        json.dump(result, f, default=float)


def _run_probe(tree: str, out_path: str, episodes: int) -> None:
    env = {**os.environ, "PYTHONPATH": tree}
    subprocess.run([sys.executable, os.path.abspath(__file__), "--probe", out_path, "--episodes", str(episodes)],
                   cwd=tree, env=env, check=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--against", help="git revision to compare with")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--probe", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.probe:
        probe(args.probe, args.episodes)
        return
    if not args.against:
        parser.error("--against: a git revision is required")
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    scratch = tempfile.mkdtemp(prefix="rollout_equivalence_")
    before = os.path.join(scratch, "before")
    subprocess.run(["git", "-C", here, "worktree", "add", "--detach", before, args.against], check=True,
                   capture_output=True)
    try:
        _run_probe(before, os.path.join(scratch, "before.json"), args.episodes)
        _run_probe(here, os.path.join(scratch, "after.json"), args.episodes)
    finally:
        subprocess.run(["git", "-C", here, "worktree", "remove", "--force", before], check=False)
    old = json.load(open(os.path.join(scratch, "before.json")))
    new = json.load(open(os.path.join(scratch, "after.json")))
    print(f"| probe | {args.against} vs this tree |\n|---|---|")
    for key in old:
        print(f"| {key} | {'identical' if old[key] == new.get(key) else 'DIFFERENT'} |")


if __name__ == "__main__":
    main()
