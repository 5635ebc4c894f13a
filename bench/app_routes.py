"""Does a policy correct nav-app routes? It against the blind route follower and against itself
without cameras, on the same held-out episodes of every (task, split), nav-app routes.

    python bench/app_routes.py --policy checkpoint:runs/sft [--episodes 50] [--seed 10000] \
        [--tasks pointnav,socialnav] [--splits test,unseen] [--ablations cameras] [--json OUT]

Seeds `seed` .. `seed + episodes - 1` (10,000 and up: used by no collection, tuning or model
selection). Prints one markdown row per (task, split): SR / Cost / RC of the policy, of
`route_follower`, and of the policy under each ablation (`closed_loop.ABLATIONS`), then the SR
margin over the follower and the SR drop without cameras, the two numbers the policy is judged by.
"""
from __future__ import annotations

import argparse
import json
import os

from urbanvla_jax.evaluation import closed_loop
from urbanvla_jax.sim import env as env_lib


def cell(result: dict) -> str:
    return f"{result['sr']:.2f} / {result['cost']:.1f} / {result['rc']:.2f}"


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", required=True)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=10_000)
    parser.add_argument("--tasks", default="pointnav,socialnav")
    parser.add_argument("--splits", default="test,unseen")
    parser.add_argument("--ablations", default="cameras")
    parser.add_argument("--batch", type=int, default=25)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    ablations = [a for a in args.ablations.split(",") if a]
    runs = [(args.policy, "none"), ("route_follower", "none"), *((args.policy, a) for a in ablations)]
    header = ["task", "split", "policy", "route_follower", *(f"-{a}" for a in ablations),
              "SR margin", "SR drop without cameras"]
    print("| " + " | ".join(header) + " |\n|" + "---|" * len(header), flush=True)
    results = {}
    for task in args.tasks.split(","):
        for split in args.splits.split(","):
            config = env_lib.EnvConfig(task=task, split=split, route_noise="app")
            row = {}
            for policy, ablation in runs:
                result = closed_loop.evaluate(config, policy, args.episodes, seed=args.seed,
                                           batch=min(args.batch, args.episodes), ablation=ablation,
                                           show_progress=False)
                row["route_follower" if policy == "route_follower" else ablation] = result
            drop = f"{row['none']['sr'] - row['cameras']['sr']:+.2f}" if "cameras" in row else "-"
            cells = [cell(row["none"]), cell(row["route_follower"]), *(cell(row[a]) for a in ablations),
                     f"{row['none']['sr'] - row['route_follower']['sr']:+.2f}", drop]
            print(f"| {task} | {split} | " + " | ".join(cells) + " |", flush=True)
            results[f"{task}/{split}"] = row
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump({"policy": args.policy, "seed": args.seed, "episodes": args.episodes,
                       "results": results}, f, indent=1)
    return results


if __name__ == "__main__":
    main()
