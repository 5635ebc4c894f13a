"""The simulator datasets an SFT run trains on: collected once into a cache, then reused.

Each dataset lives in ``<data.cache_dir>/<name>``, the name given by ``data.collect.cache_key``
(task, split, policy, episodes and a digest of every other collection setting), so runs with
the same data settings share it and different settings never mix. Collection
resumes where an interrupted one stopped (``data.collect``); a dataset that exists but fails
validation is an error before any training step.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

from urbanvla_jax.data import collect, videoqa
from urbanvla_jax.data import episodes as E
from urbanvla_jax.models.urbanvla import UrbanVLAConfig
from urbanvla_jax.policy import bundle
from urbanvla_jax.policy import checkpoint as policy_checkpoint
from urbanvla_jax.runs import checkpointer as run_checkpoint


def _image_size(model: UrbanVLAConfig) -> int:
    h, w = model.image_size
    if h != w:
        raise ValueError(f"model.image_size: the simulator renders square cameras, got {(h, w)}")
    return int(h)


def collect_config(config, model: UrbanVLAConfig, task: str, episodes: int, seed: int, *,
                   policy: str = "expert", render: bool = True):
    """The simulator collection (train split, ``data.route_noise`` routes) behind a dataset of this run."""
    d = config.data
    # Drift settings shape drifting_expert episodes only; the others keep the defaults (and so
    # their cache keys).
    drift = ({"drift_prob": d.drift.prob, "drift_steps": d.drift.steps, "drift_max_m": d.drift.max_m}
             if policy == "drifting_expert" else {})
    return collect.CollectConfig(
        task=task, split="train", episodes=episodes, out="-",  # cached() picks the directory
        policy=policy, seed=seed, batch_size=min(8, episodes), image_size=_image_size(model),
        route_noise=d.route_noise, max_steps=d.max_steps, num_waypoints=model.num_waypoints, render=render,
        **drift,
    )


# Behaviour policy -> (the data config key of its per-task episode counts, its collection seed
# offset: each policy drives other scenes; offset 1 is the VideoQA's).
BEHAVIOURS = {"expert": ("episodes", 0), "noisy_expert": ("noisy_episodes", 2),
              "drifting_expert": ("drift_episodes", 3)}
DAGGER_SEED_OFFSET = 4


def policy_identity(spec: str) -> str:
    """A digest of what a learned policy ``checkpoint:RUN`` / ``bundle:DIR`` is: the files of the
    run's newest checkpoint (its saved digest, or the files themselves) or the bundle's manifest
    (which holds its params' sha256), so that a run retrained in the same folder is another policy."""
    kind, _, path = spec.partition(":")
    if kind == "checkpoint":
        _, step = policy_checkpoint.read_record(path, field="data.dagger.policy")
        step_dir = Path(path) / "checkpoints" / str(step)
        files = run_checkpoint.saved_digest(step_dir) or run_checkpoint.step_digest(step_dir)
        text = json.dumps({"step": step, "files": files}, sort_keys=True)
    elif kind == "bundle":
        text = json.dumps(bundle.read_manifest(Path(path)), sort_keys=True)
    else:
        raise ValueError(f"data.dagger.policy: expected 'checkpoint:RUN' or 'bundle:DIR', got {spec!r}")
    return hashlib.sha256(text.encode()).hexdigest()[:10]


def cached_dagger(config, model: UrbanVLAConfig, task: str, episodes: int, *, progress: bool = True) -> Path:
    """Directory of the DAgger (Ross et al. 2011) dataset of ``task``: train-split episodes driven by
    the learned policy ``data.dagger.policy``, every step labelled with the expert's plan (the states
    its own errors lead to), collected if missing (with a progress bar if ``progress``); the folder
    name carries ``policy_identity``."""
    d = config.data
    spec = d.dagger.policy
    collection = collect_config(config, model, task, episodes, d.collect_seed + DAGGER_SEED_OFFSET, policy=spec)
    root = collect.cached(collection, d.cache_dir, identity=policy_identity(spec), progress=progress)
    E.validate(root)
    return Path(root)


def cached_navigation(config, model: UrbanVLAConfig, task: str, episodes: int,
                       policy: str = "expert", *, progress: bool = True) -> Path:
    """Directory of the ``task`` dataset of the train split driven by ``policy`` (a key of
    ``BEHAVIOURS``; the target is the expert's plan always), collected if missing (with a progress
    bar if ``progress``)."""
    d = config.data
    seed = d.collect_seed + BEHAVIOURS[policy][1]
    root = collect.cached(collect_config(config, model, task, episodes, seed, policy=policy), d.cache_dir,
                          progress=progress)
    E.validate(root)
    return Path(root)


def cached_videoqa(config, model: UrbanVLAConfig, episodes: int) -> Path:
    """Directory of the simulator VideoQA dataset, generated if missing: SocialNav rollouts of the
    drifting expert, so that the agent is often off the walking path and "where is the path"
    questions have every answer."""
    d = config.data
    collection = collect_config(config, model, "socialnav", episodes, d.collect_seed + 1,
                                policy="drifting_expert")
    root = videoqa.cached_sim_videoqa(collection, d.cache_dir, num_frames=model.max_frames)
    videoqa.validate_videoqa(root)
    return Path(root)


def ensure_sft_datasets(config, model: UrbanVLAConfig, *,
                        progress: bool = True) -> tuple[list[Path], list[Path]]:
    """(navigation dataset dirs, VideoQA dataset dirs) of an SFT config, collected if missing (with
    progress bars if ``progress``)."""
    navigation = [
        cached_navigation(config, model, task, int(n), policy, progress=progress)
        for policy, (key, _) in BEHAVIOURS.items()
        for task, n in config.data[key].items() if int(n) > 0
    ]
    dagger = config.data.get("dagger")                  # absent in older runs' configs
    if dagger is not None and dagger.policy:
        navigation += [cached_dagger(config, model, task, int(n), progress=progress)
                       for task, n in dagger.episodes.items() if int(n) > 0]
    if not navigation:
        raise ValueError(f"data.episodes: expected at least one task with episodes > 0, "
                         f"got {dict(config.data.episodes)}")
    videoqa = []
    if config.loss.videoqa_ratio > 0 and config.data.videoqa_episodes > 0:
        videoqa.append(cached_videoqa(config, model, int(config.data.videoqa_episodes)))
    return navigation, videoqa
