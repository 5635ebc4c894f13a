"""Reinforcement fine-tuning (paper §III-C), the training task ``rft``: IQL (``train.iql``) on
rollouts of the SFT policy and of the noisy expert, started from an SFT run.

The data are simulator episodes collected once into the dataset cache (``rft_datasets``),
labelled with rewards (``data.pipeline``, IQL mode); the model starts from the SFT run named by
``init_from`` (``warm_start_from``), its IQL heads fresh; the final evaluation is SFT's.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

from urbanvla_jax.data import collect, pipeline
from urbanvla_jax.models.urbanvla import UrbanVLA, init_params
from urbanvla_jax.parallel import distributed
from urbanvla_jax.policy import checkpoint as policy_checkpoint
from urbanvla_jax.train import loop, optim, recipe, sft
from urbanvla_jax.train.datasets import collect_config
from urbanvla_jax.train.iql import TARGET_Q, IQLConfig, make_iql_step, policy_params, with_target_q


def rft_datasets(config, model_config, *, progress: bool = True) -> list:
    """Offline RFT dataset directories (collected into ``data.cache_dir`` if missing, with progress
    bars if ``progress``).

    Per task of ``data.rft.tasks``: expert, ``noisy_expert`` and rollouts of the SFT policy
    (``checkpoint:<init_from>``), train split, nav-app routes, each with reward terms per step.
    A policy-rollout dataset is keyed by the SFT run's path: retrain into a new run directory.
    """
    r = config.data.rft
    sources = {"expert": r.expert, "noisy_expert": r.noisy_expert}
    if r.policy_rollouts > 0:
        if not config.init_from:
            raise ValueError("data.rft.policy_rollouts: > 0 needs init_from (the SFT run to roll out)")
        sources[f"checkpoint:{Path(config.init_from).expanduser().resolve()}"] = r.policy_rollouts
    roots = [
        collect.cached(collect_config(config, model_config, task, int(episodes), r.seed,
                                      policy=policy, render=r.render), config.data.cache_dir, progress=progress)
        for task in r.tasks
        for policy, episodes in sources.items()
        if int(episodes) > 0
    ]
    if not roots:
        raise ValueError(f"data.rft: expected episodes > 0 for some source, got {r.to_dict()}")
    return roots


def warm_start_from(init_from: str, record: policy_checkpoint.PolicyRecord):
    """``(params, mesh) -> params``: the SFT run's newest policy params (+ target Q copy), read
    alone (no optimizer state) onto the same shardings. The SFT run must have trained this run's
    policy ``record``: its model, tokenizer and chat format."""

    def warm_start(params, mesh):
        sft_record, sft_params, _ = policy_checkpoint.restore(init_from, mesh, field="init_from")
        if sft_record.model != record.model:
            raise ValueError(f"init_from: {init_from} trained a model of another shape than this run's "
                             f"({sft_record.model!r} vs {record.model!r})")
        if (sft_record.tokenizer_json, sft_record.inputs.chat_format) != (record.tokenizer_json,
                                                                         record.inputs.chat_format):
            raise ValueError(f"init_from: {init_from} was trained with another tokenizer or chat format than "
                             "this run's; set init.llm and model.chat_format as in that SFT run")
        return with_target_q(sft_params)

    return warm_start


def make_task(config, make_data=None, *, progress: bool = True):
    """The RFT (IQL) job of ``config`` for ``loop.train``.

    ``make_data`` replaces the default offline data (``rft_datasets``, collected with progress bars
    if ``progress``) with any iterator factory of IQL batches.
    """
    init = recipe.init_paths(config)
    if init.get("urbanvla") or init.get("dinov2") or init.get("siglip"):
        raise ValueError("init: RFT starts from its SFT run (init_from); only init.llm may be set, to name "
                         f"the SFT run's tokenizer; got {init}")
    record = recipe.run_record(config)
    model_cfg = record.model
    model = UrbanVLA(model_cfg)
    iql_cfg = IQLConfig(**config.iql.to_dict())
    schedule = optim.learning_rate(config.optimizer, config.steps)
    tx = optim.make_optimizer(config.optimizer, config.steps)
    if not any(TARGET_Q in pattern for pattern in config.optimizer.freeze):
        raise ValueError(f"optimizer.freeze: must freeze {TARGET_Q!r} (Polyak-updated only), "
                         f"got {config.optimizer.freeze}")
    if make_data is None:
        def make_data():
            datasets = distributed.primary_first(lambda: rft_datasets(config, model_cfg, progress=progress))
            pipe = dataclasses.replace(recipe.pipeline_config(config, record.inputs, datasets), mode="iql")
            return iter(pipeline.make_pipeline(pipe))

    return loop.Task(
        init_params=lambda rng: with_target_q(init_params(model, rng)),
        tx=tx,
        step=make_iql_step(model, tx, iql_cfg, schedule, freeze=tuple(config.optimizer.freeze)),
        make_data=make_data,
        freeze=tuple(config.optimizer.freeze),
        tokens_per_sample=recipe.tokens_per_sample(model_cfg, config.data.max_tokens),
        warm_start=warm_start_from(config.init_from, record) if config.init_from else None,
        policy=record.to_json(),
        policy_params=policy_params,
    )


def make_evaluation(config, *, progress: bool = True):
    """Closed-loop evaluation of the finished RFT run (as for SFT, on ``config.eval``)."""
    return sft.make_evaluation(config, progress=progress)
