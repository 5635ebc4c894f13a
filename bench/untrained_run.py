"""A training run with freshly initialised params, for benches whose numbers do not depend on the
weights' values (latency, throughput): one checkpoint written as the trainer writes it."""
from __future__ import annotations

from pathlib import Path

import jax

from urbanvla_jax.parallel import mesh as mesh_lib
from urbanvla_jax.runs.checkpointer import Checkpointer
from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import loop, sft


def write_untrained_run(config, workdir: Path) -> Path:
    """``workdir`` holding one checkpoint of ``config``'s SFT task at its initial params."""
    task = sft.make_task(config, make_data=lambda: None)
    mesh = mesh_lib.make_mesh({"data": 1}, jax.devices()[:1])
    init, _, _ = loop.create_state(task, mesh, jax.random.key(0))
    checkpointer = Checkpointer(workdir, async_save=False)
    loop.save_checkpoint(checkpointer, task, 1, init(jax.random.key(config.seed)), None, config_lib.to_json(config))
    checkpointer.close()
    return workdir
