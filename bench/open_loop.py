"""Open-loop trajectory error on held-out nav-app-route frames: the policy against the expert's labels.

    python bench/open_loop.py --runs RUN [RUN ...] [--episodes 6] [--collect-seed 1] \
        [--tasks pointnav,socialnav] [--splits test] [--behaviours expert,noisy_expert,drifting_expert] \
        [--max-samples 768] [--json OUT]

Held-out datasets are collected once into the dataset cache, on worlds of the held-out splits: per
(task, split, behaviour policy), ``--episodes`` episodes of collection seed ``--collect-seed`` (episode
seeds ``100,000 * collect_seed ..``: 1 and up give seeds above 10,000, for reported numbers; 0 gives
development seeds, for choosing a recipe) on nav-app
routes, every step labelled with the expert's timed trajectory, so that the perturbed and drifting behaviours
give recovery states. For each run it prints, on the same samples (nav-app routes as recorded, no
HTL), the normalised trajectory MSE, the average and final waypoint errors (m) and the lateral
error at the last waypoint (m), and the same with mid-grey camera frames (what the cameras carry)
and for blind pure pursuit of the sample's roadbook (``sim.route_follower``: what the blind
follower would do). A policy that uses its eyes has clearly smaller errors than both.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from urbanvla_jax.models.urbanvla import navigation_keys
from urbanvla_jax.policy import checkpoint as policy_checkpoint
from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import open_loop, recipe

DEFAULT_CACHE = "~/.cache/urbanvla_jax/datasets"


def evaluate_run(run: str, datasets: dict[str, str], max_samples: int) -> dict:
    """``{"run", "step", cell: open_loop.check's errors, "mean": their mean}`` of a run's checkpoint."""
    record, params, step = policy_checkpoint.restore(run, field="--runs")
    config = config_lib.from_json((Path(run) / "config.json").read_text())
    keys = navigation_keys(record.model)
    cells = {cell: open_loop.batches(recipe.pipeline_config(config, record.inputs, [root],
                                                         tokenizer_json=record.tokenizer_json), keys, max_samples)
             for cell, root in datasets.items()}
    result = open_loop.check(open_loop.errors_fn(record.model), params, cells, keys)
    return {"run": run, "step": step, **result, "mean": open_loop.cell_mean(result)}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", nargs="+", required=True)
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--collect-seed", type=int, default=1)
    parser.add_argument("--tasks", default="pointnav,socialnav")
    parser.add_argument("--splits", default="test")
    parser.add_argument("--behaviours", default=",".join(open_loop.BEHAVIOURS),
                        help="collect policies of the episodes, e.g. also checkpoint:RUN (the learner's own states)")
    parser.add_argument("--max-samples", type=int, default=768)
    parser.add_argument("--cache-dir", default=DEFAULT_CACHE)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    if args.collect_seed < 0:
        parser.error(f"--collect-seed: expected >= 0, got {args.collect_seed}")
    record, _ = policy_checkpoint.read_record(args.runs[0], field="--runs")
    datasets = open_loop.heldout_datasets(
        args.tasks.split(","), args.splits.split(","), args.behaviours.split(","), episodes=args.episodes,
        collect_seed=args.collect_seed, image_size=int(record.model.image_size[0]),
        num_waypoints=record.model.num_waypoints, cache_dir=args.cache_dir)
    header = ["run", "cell", "samples", "MSE", "ADE m", "FDE m", "lateral m", "grey: FDE m", "grey: lateral m",
              "pure pursuit: FDE m", "pure pursuit: lateral m"]
    print("| " + " | ".join(header) + " |\n|" + "---|" * len(header), flush=True)
    results = {}
    for run in args.runs:
        result = results[run] = evaluate_run(run, datasets, args.max_samples)
        cells = list(datasets)
        for cell in [*cells, "mean"]:
            r = result[cell]
            samples = sum(result[c]["samples"] for c in cells) if cell == "mean" else r["samples"]
            print(f"| {run} | {cell} | {samples} | {r['mse']:.4f} | {r['ade_m']:.3f} | {r['fde_m']:.3f} | "
                  f"{r['lateral_m']:.3f} | {r['grey_fde_m']:.3f} | {r['grey_lateral_m']:.3f} | "
                  f"{r['follower_fde_m']:.3f} | {r['follower_lateral_m']:.3f} |", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
