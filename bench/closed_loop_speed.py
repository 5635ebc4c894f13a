"""Where closed-loop evaluation of a learned policy spends its time, and how many decisions a second.

    python bench/closed_loop_speed.py --policy checkpoint:runs/sft [--episodes 50] [--batch 25] \
        [--task pointnav] [--split test] [--seed 10000] [--compare REV]

Runs what ``bench/app_routes.py`` runs for one cell (``evaluation.closed_loop``: the policy's
rollouts on nav-app routes, then the expert's reference rollouts without rendering) and reports
episode decisions per second (decisions the episodes took, over the policy rollouts' wall time,
compilation included) and the split of that time: the policy's input building (camera history,
resize, roadbook, tokens), its compiled act (until the trajectory is on the host), and the rest
(the simulator's step with its rendering, host copies), beside the expert's reference rollouts.
``--compare REV`` runs the same measurement with the package of git revision REV (a temporary
worktree) first, in its own process on the same machine, and prints both and the speed-up.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

from urbanvla_jax.evaluation import closed_loop
from urbanvla_jax.policy import registry
from urbanvla_jax.sim import env as env_lib
from urbanvla_jax.sim import expert as expert_lib


class TimedPolicy:
    """A learned policy whose per-call ``timings`` (inputs, compute) are summed over a run."""

    def __init__(self, policy):
        self.policy, self.inputs_s, self.compute_s, self.calls = policy, 0.0, 0.0, 0

    def __getattr__(self, name):
        return getattr(self.policy, name)

    def reset(self, batch_size: int) -> None:
        self.policy.reset(batch_size)

    def __call__(self, observation):
        trajectory = self.policy(observation)
        self.inputs_s += self.policy.timings["inputs"]
        self.compute_s += self.policy.timings["compute"]
        self.calls += 1
        return trajectory


def measure(policy_spec: str, task: str, split: str, episodes: int, batch: int, seed: int) -> dict:
    config = env_lib.EnvConfig(task=task, split=split, route_noise="app")
    seeds = list(range(seed, seed + episodes))
    chunks = [seeds[i:i + batch] for i in range(0, episodes, batch)]
    policy = TimedPolicy(registry.make_policy(policy_spec))
    start = time.perf_counter()
    outcomes = [o for chunk in chunks for o in closed_loop.rollout(config, chunk, policy)]
    policy_s = time.perf_counter() - start
    start = time.perf_counter()
    blind = dataclasses.replace(config, render=False)
    for chunk in chunks:
        closed_loop.rollout(blind, chunk, expert_lib.ExpertPolicy())
    expert_s = time.perf_counter() - start
    steps = sum(o["steps"] for o in outcomes)
    return {
        "policy": policy_spec, "task": task, "split": split, "episodes": episodes, "batch": batch,
        "sr": round(sum(o["success"] for o in outcomes) / episodes, 3), "episode_decisions": steps,
        "policy_calls": policy.calls, "policy_rollouts_s": round(policy_s, 1),
        "episode_decisions_per_s": round(steps / policy_s, 2),
        "inputs_s": round(policy.inputs_s, 1), "act_s": round(policy.compute_s, 1),
        "simulator_and_host_s": round(policy_s - policy.inputs_s - policy.compute_s, 1),
        "expert_reference_s": round(expert_s, 1), "cell_s": round(policy_s + expert_s, 1),
    }


def _measure_in(root: pathlib.Path, args) -> dict:
    """``measure`` in a child process that imports the package from ``root``."""
    command = [sys.executable, __file__, "--policy", args.policy, "--task", args.task, "--split", args.split,
               "--episodes", str(args.episodes), "--batch", str(args.batch), "--seed", str(args.seed)]
    env = dict(os.environ, PYTHONPATH=str(root))
    out = subprocess.run(command, env=env, check=True, capture_output=True, text=True)
    return json.loads(out.stdout)


def compare(revision: str, args) -> dict:
    repo = pathlib.Path(__file__).resolve().parent.parent
    with tempfile.TemporaryDirectory() as scratch:
        worktree = pathlib.Path(scratch) / "old"
        subprocess.run(["git", "-C", str(repo), "worktree", "add", "--detach", "--quiet", str(worktree), revision],
                       check=True)
        try:
            old = _measure_in(worktree, args)
        finally:
            subprocess.run(["git", "-C", str(repo), "worktree", "remove", "--force", str(worktree)], check=True)
    new = _measure_in(repo, args)
    return {"revision": revision, "old": old, "new": new,
            "speedup": round(new["episode_decisions_per_s"] / old["episode_decisions_per_s"], 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", required=True, help="a learned policy: checkpoint:DIR or bundle:DIR")
    parser.add_argument("--task", default="pointnav", choices=env_lib.TASKS)
    parser.add_argument("--split", default="test", choices=env_lib.SPLITS)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--batch", type=int, default=25)
    parser.add_argument("--seed", type=int, default=10_000)
    parser.add_argument("--compare", metavar="REV", default="", help="also measure git revision REV, first")
    args = parser.parse_args()
    if not args.policy.startswith(registry.LEARNED):
        raise SystemExit(f"--policy: expected a learned policy ({' or '.join(registry.LEARNED)}), got {args.policy!r}")
    result = compare(args.compare, args) if args.compare else measure(
        args.policy, args.task, args.split, args.episodes, args.batch, args.seed)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
