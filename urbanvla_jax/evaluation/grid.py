"""A finished run's final closed-loop evaluation: every cell of its ``eval`` config section.

The training loop runs it once a run is done (``python -m urbanvla_jax.train.evaluation WORKDIR``
for a multi-process run) and writes ``<workdir>/evaluation.json``.
"""
from __future__ import annotations

from collections.abc import Callable

from urbanvla_jax.evaluation import closed_loop
from urbanvla_jax.sim import env as env_lib
from urbanvla_jax.sim import render as render_lib


def make_evaluation(eval_config, *, task: str, image_size: int,
                    progress: bool = True) -> Callable[[object], dict]:
    """``workdir -> results`` of a run of training task ``task`` whose model sees ``image_size``
    square images, with progress bars if ``progress``.

    Runs ``closed_loop.evaluate`` for the run's checkpoint policy, the same policy under each of
    ``eval.ablations`` (``closed_loop.ABLATIONS``; nav-app route cells only) and ``eval.baselines``
    on every (task, split, route noise) of ``eval_config``, prints Table I style rows, and returns
    ``{"<policy>[-<ablation>]/<task>/<split>/<noise>": result}`` (without per-episode lists).
    Unknown ablations are a ``ValueError`` before anything runs.
    """
    e = eval_config
    ablations = tuple(e.get("ablations", ()))          # absent in older runs' configs
    unknown = [a for a in ablations if a not in closed_loop.ABLATIONS[1:]]
    if unknown:
        raise ValueError(f"eval.ablations: expected names from {closed_loop.ABLATIONS[1:]}, got {unknown}")

    def run(workdir) -> dict:
        camera = render_lib.CameraConfig(height=image_size, width=image_size)
        results = {}
        trained = f"checkpoint:{workdir}"
        runs = [(trained, "none"), *((trained, a) for a in ablations), *((b, "none") for b in e.baselines)]
        for policy, ablation in runs:
            for env_task in e.tasks:
                for split in e.splits:
                    for noise in e.route_noise:
                        if ablation != "none" and noise != "app":
                            continue            # ablations answer how nav-app routes are corrected
                        env = env_lib.EnvConfig(task=env_task, split=split, route_noise=noise, camera=camera)
                        result = closed_loop.evaluate(env, policy, e.episodes, seed=e.seed,
                                                      batch=min(e.batch, e.episodes), ablation=ablation,
                                                      show_progress=progress)
                        print(closed_loop.format_row(result), flush=True)
                        name = task if policy == trained else policy
                        if ablation != "none":
                            name = f"{name}-{ablation}"
                        results[f"{name}/{env_task}/{split}/{noise}"] = {
                            k: v for k, v in result.items() if k != "per_episode"
                        }
        return results

    return run
