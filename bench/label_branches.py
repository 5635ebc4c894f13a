"""What labelling by branches costs collection: a branch (the expert driving on N decisions,
physics only) against a rendered decision, and whole collections with and without them.

    python bench/label_branches.py [--task socialnav] [--batch 8] [--decisions 40] [--repeats 3]

Every step of a non-expert collection is labelled by ``sim.expert.continuation`` (N decisions of
the privileged expert from the step's state: its plan, five physics substeps, no render); the clean
expert's recorded future needs none. Measured in one run, on the same B episodes of the train
split: one rendered decision of the expert (plan + physics + the 4-camera render), one batched
branch, and ``data.collect.rollout_group`` of `--decisions` decisions for ``expert`` (no branches
but its last N - 1) and ``noisy_expert`` (a branch at every decision). Prints a markdown table.
"""
from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import numpy as np

from urbanvla_jax.data import collect
from urbanvla_jax.sim import env as env_lib
from urbanvla_jax.sim import expert as expert_lib


def best_seconds(fn, repeats: int) -> float:
    """The fastest of ``repeats`` timed calls of ``fn`` (after one untimed call that compiles);
    ``fn`` returns once its work is done."""
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="socialnav")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--decisions", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    config = collect.CollectConfig(task=args.task, episodes=args.batch, batch_size=args.batch, out="-",
                                   max_steps=args.decisions)
    env_config = collect.env_config(config)
    params = jax.device_put(env_lib.make_params(env_config, [config.episode_seed(i) for i in range(args.batch)]))
    state, obs = env_lib.batch_reset(params, jax.vmap(jax.random.key)(np.arange(args.batch, dtype=np.uint32)))
    expert = expert_lib.ExpertPolicy(num_waypoints=config.num_waypoints)
    expert.bind(params)

    def decision():
        jax.block_until_ready(env_lib.batch_step(params, state, expert(obs))[1].images)

    decide_s = best_seconds(decision, args.repeats)
    branch_s = best_seconds(lambda: expert.continuations(params, state), args.repeats)
    rollouts = {}
    for policy in ("expert", "noisy_expert"):
        group = dataclasses.replace(config, policy=policy)
        rollouts[policy] = best_seconds(lambda g=group: collect.rollout_group(g, list(range(args.batch))),
                                        args.repeats)
    n = config.num_waypoints
    print(f"{args.task}, batch {args.batch}, N = {n} waypoints, {args.decisions} decisions per collection\n")
    print("| what | seconds | per episode-decision, ms | ratio to a rendered decision |\n|---|---:|---:|---:|")
    print(f"| rendered expert decision | {decide_s:.4f} | {1e3 * decide_s / args.batch:.2f} | 1.00 |")
    print(f"| branch ({n} physics-only expert decisions) | {branch_s:.4f} | {1e3 * branch_s / args.batch:.2f} | "
          f"{branch_s / decide_s:.2f} |")
    print(f"| one branched decision | {branch_s / n:.4f} | {1e3 * branch_s / n / args.batch:.2f} | "
          f"{branch_s / n / decide_s:.2f} |")
    for policy, seconds in rollouts.items():
        per = seconds / args.decisions
        print(f"| collection, {policy} | {seconds:.2f} | {1e3 * per / args.batch:.2f} | {per / decide_s:.2f} |")


if __name__ == "__main__":
    main()
