"""The generic training loop: sharded state, jitted step, checkpoints, logging, final evaluation.

A training job (SFT, IQL, ...) is a ``Task``: how to create its params, its optimizer, its
pure step and its data. The loop owns everything around them:

* the (data, fsdp, tensor) mesh from ``config.mesh``;
* the state created already sharded: ``jax.eval_shape`` of the init -> shardings from the
  params' logical axis names (``parallel.mesh.tree_shardings``; optimizer moments follow
  their parameter) -> ``jax.jit(init, out_shardings=...)``;
* ``jax.jit(step, in_shardings=(state, batch), out_shardings=(state, replicated),
  donate_argnums=0)``; host batches become global arrays with
  ``jax.make_array_from_process_local_data`` (leading dim over ``data`` x ``fsdp``);
* orbax checkpoints with the data iterator's position (resume is exact), SIGTERM/SIGINT
  save-and-stop, ``metrics.jsonl``, TensorBoard, ``curves.png``, and an optional final
  closed-loop evaluation.
"""
from __future__ import annotations

import contextlib
import dataclasses
import functools
import importlib
import json
import logging
import math
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import AbstractMesh, AxisType, NamedSharding, PartitionSpec

from urbanvla_jax import pytree
from urbanvla_jax.parallel import distributed
from urbanvla_jax.parallel import mesh as mesh_lib
from urbanvla_jax.pytree import path_to_str
from urbanvla_jax.runs import run_dir
from urbanvla_jax.runs.checkpointer import Checkpointer, StopRequest
from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import flops, optim
from urbanvla_jax.train.state import TrainState

log = logging.getLogger(__name__)

Batch = Any
Metrics = dict[str, Any]


# config.task -> module providing ``make_task(config, *, progress) -> Task`` and
# ``make_evaluation(config, *, progress) -> (workdir -> dict) | None`` (``progress``: progress bars).
TASK_MODULES = {"sft": "urbanvla_jax.train.sft", "rft": "urbanvla_jax.train.rft",
                "perception": "urbanvla_jax.train.perception"}
CURVES = ("loss", "trajectory_mse", "videoqa_ce", "ade_m", "fde_m")


def task_module(config):
    """The module implementing ``config.task``."""
    if config.task not in TASK_MODULES:
        raise ValueError(f"config.task: expected one of {sorted(TASK_MODULES)}, got {config.task!r}")
    return importlib.import_module(TASK_MODULES[config.task])


@dataclasses.dataclass(frozen=True)
class Task:
    """What a training job plugs into the loop.

    Attributes:
      init_params: ``rng -> params`` boxed with logical axis names (pure; traced under
        ``jax.eval_shape`` and ``jax.jit``).
      tx: the optimizer of all params (freezing included).
      step: pure ``(TrainState, batch) -> (TrainState, metrics)``; metrics are scalars.
      make_data: ``() -> iterator`` of host (numpy) batches, a grain iterator with
        ``get_state``/``set_state`` (its position is checkpointed). Called only when training.
      freeze: regexes of frozen param paths (for the dry-run's trainable/frozen counts).
      tokens_per_sample: decoder sequence length of one sample (for the dry-run report).
      warm_start: ``(params, mesh) -> params`` replacing the fresh params of a new run (not
        a resumed one) with pretrained ones of the same structure and shardings (RFT starts
        from its SFT run this way).
      policy: the JSON record of the policy this job trains (``policy.checkpoint.PolicyRecord``);
        with it, every checkpoint also holds ``policy_params(params)`` as its own ``params`` item,
        so that driving reads the policy's params alone.
      policy_params: the policy's params of the job's params (default: all of them).
      flops_per_sample: model FLOPs of one sample's training step (``train.flops``), for the
        dry run's throughput estimate.
      activation_bytes: ``local batch -> bytes`` of one device's activations in the step (with
        the model's remat), for the dry run's memory report.
      init_report: what ``warm_start`` reads from which checkpoint, for the dry run.
      init_paths: the param paths ``warm_start`` replaces, for the dry run's memory report.
      prepare: work to finish before the run starts (a stage it initialises from); called by
        ``train`` on a new run only, before the workdir is touched.
      curves: the logged metrics ``curves.png`` plots, one panel each; a tuple of names shares a
        panel.
      make_validation: ``() -> (params -> metrics)``, called once when training starts; the
        returned check runs on the params every ``validate_every`` steps and after the last step,
        its metrics logged with that step's (the SFT open-loop check).
      validate_every: steps between validations (0: none).
      check_batch: ``(data-parallel size, JAX processes) -> None``, a ``ValueError`` when the task's
        batches do not split over them (SFT's navigation and VideoQA shares, ``recipe.split_batch``);
        ``train`` calls it before anything is collected, compiled or written.
    """

    init_params: Callable[[jax.Array], Any]
    tx: optax.GradientTransformation
    step: Callable[[TrainState, Batch], tuple[TrainState, Metrics]]
    make_data: Callable[[], Iterator[Batch]]
    freeze: tuple[str, ...] = ()
    tokens_per_sample: int | None = None
    warm_start: Callable[[Any, Any], Any] | None = None
    policy: dict | None = None
    policy_params: Callable[[Any], Any] = lambda params: params
    flops_per_sample: float | None = None
    activation_bytes: Callable[[int], int] | None = None
    init_report: str | None = None
    init_paths: tuple[str, ...] = ()
    prepare: Callable[[], None] | None = None
    curves: tuple[str | tuple[str, ...], ...] = CURVES
    make_validation: Callable[[], Callable[[Any], Metrics]] | None = None
    validate_every: int = 0
    check_batch: Callable[[int, int], None] | None = None


# ----------------------------------------------------------------------------- sharding


def _values(boxed_tree):
    """The values of a tree of ``nn.Partitioned`` boxes, without sharding constraints."""
    return jax.tree.map(
        lambda x: x.unbox(apply_constraint=False) if isinstance(x, nn.Partitioned) else x,
        boxed_tree, is_leaf=lambda x: isinstance(x, nn.Partitioned),
    )


def state_shardings(mesh, abstract_state, abstract_boxed_params):
    """Sharding of every leaf of a (TrainState-like) pytree on ``mesh`` (or an AbstractMesh).

    Parameters get ``parallel.mesh.tree_shardings`` of their logical axis names. Any other
    leaf whose path ends with a parameter's path and has that parameter's shape (its Adam
    moments, an IQL target copy) gets the parameter's sharding; the rest (step, rng,
    counters) is replicated.
    """
    param_shardings = mesh_lib.tree_shardings(mesh, abstract_boxed_params)
    params = {
        path_to_str(path): (tuple(leaf.shape), sharding)
        for (path, sharding), leaf in zip(
            jax.tree_util.tree_flatten_with_path(param_shardings)[0],
            jax.tree.leaves(_values(abstract_boxed_params)),
        )
    }
    replicated = NamedSharding(mesh, PartitionSpec())

    def sharding(path, leaf) -> NamedSharding:
        parts = path_to_str(path).split("/")
        for i in range(len(parts)):
            match = params.get("/".join(parts[i:]))
            if match is not None and match[0] == tuple(leaf.shape):
                return match[1]
        return replicated

    return jax.tree_util.tree_map_with_path(sharding, abstract_state)


def _init_fn(task: Task) -> Callable[[jax.Array], TrainState]:
    def init(rng: jax.Array) -> TrainState:
        params_rng, state_rng = jax.random.split(rng)
        params = nn.unbox(task.init_params(params_rng))
        return TrainState.create(params, task.tx.init(params), state_rng)

    return init


def abstract_train_state(task: Task, rng: jax.Array):
    """(abstract TrainState, abstract boxed params), no allocation."""
    boxed = jax.eval_shape(task.init_params, jax.random.split(rng)[0])
    return jax.eval_shape(_init_fn(task), rng), boxed


def data_parallel_size(config, num_devices: int) -> int:
    """Devices a batch is split over: ``data`` x ``fsdp`` of ``config.mesh`` on ``num_devices``."""
    data, fsdp, _ = mesh_lib.resolve_mesh_shape(dict(config.mesh), num_devices)
    return data * fsdp


def check_batch(config, task: Task, num_devices: int, processes: int) -> None:
    """``ValueError`` unless the batches split over the data-parallel devices of ``config.mesh`` on
    ``num_devices`` and over ``processes`` JAX processes: ``task.check_batch``, or without one a
    ``batch_size`` divisible by both."""
    shards = data_parallel_size(config, num_devices)
    if task.check_batch is not None:
        task.check_batch(shards, processes)
    elif config.batch_size % shards or config.batch_size % processes:
        raise ValueError(f"batch_size: expected a multiple of the data-parallel size {shards} (mesh data x fsdp on "
                         f"{num_devices} devices) and of the {processes} JAX processes, got {config.batch_size}")


def batch_sharding(mesh, ndim: int) -> NamedSharding:
    """Leading (batch) dim over the data-parallel axes, the rest replicated."""
    return mesh_lib.logical_sharding(mesh, ("batch",) + (None,) * (ndim - 1))


def global_batch(batch: Batch, mesh) -> Batch:
    """Host batch (this process's rows) -> global jax arrays sharded over ``data`` x ``fsdp``."""
    shards = mesh.shape["data"] * mesh.shape["fsdp"]
    for path, x in jax.tree_util.tree_flatten_with_path(batch)[0]:
        rows = np.shape(x)[0] * jax.process_count()
        if rows % shards:
            raise ValueError(
                f"batch {path_to_str(path)}: global batch of {rows} rows is not divisible by "
                f"the data x fsdp mesh size {shards}"
            )
    return jax.tree.map(
        lambda x: jax.make_array_from_process_local_data(batch_sharding(mesh, np.ndim(x)), np.asarray(x)),
        batch,
    )


# ----------------------------------------------------------------------------- logging


class MetricsWriter:
    """``metrics.jsonl`` rows and TensorBoard scalars under the workdir, written by process 0 only
    (the metrics are global: every process computes the same values).

    The file is only appended to. ``continues``: it holds rows of an earlier invocation; the run
    then logs its first step, whose row supersedes those of that step and later (``current_rows``)."""

    def __init__(self, workdir: Path):
        self.path = workdir / "metrics.jsonl"
        self._file = self._tb = None
        self.continues = False
        if not distributed.is_primary():
            return
        self.continues = self.path.exists() and self.path.stat().st_size > 0
        self._file = self.path.open("a")
        from tensorboardX import SummaryWriter

        self._tb = SummaryWriter(str(workdir / "tensorboard"))

    def write(self, step: int, metrics: dict[str, float]) -> None:
        if self._file is None:
            return
        row = {"step": step, **{k: float(v) for k, v in metrics.items()}}
        self._file.write(json.dumps(row) + "\n")
        self._file.flush()
        if self._tb is not None:
            for key, value in metrics.items():
                self._tb.add_scalar(f"train/{key}", float(value), step)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._tb.close()


def current_rows(rows: list[dict]) -> list[dict]:
    """The rows of the run's current history: a row whose step does not follow the one before it
    starts a later invocation (resumed from an earlier checkpoint, or from scratch), and supersedes
    the rows of its step and later written before it."""
    kept: list[dict] = []
    for row in rows:
        while kept and kept[-1]["step"] >= row["step"]:
            kept.pop()
        kept.append(row)
    return kept


def read_metrics(workdir: str | Path) -> list[dict]:
    """Rows of ``<workdir>/metrics.jsonl`` of the run's current history (``current_rows``)."""
    path = Path(workdir) / "metrics.jsonl"
    return current_rows([json.loads(line) for line in path.read_text().splitlines() if line.strip()])


LOG_SCALE = ("loss", "trajectory_mse", "videoqa_ce", "semantic_ce", "geometry_mse")


def plot_curves(workdir: Path, keys=CURVES) -> Path:
    """``<workdir>/curves.png``: the logged losses and errors against the step, a panel per entry
    of ``keys`` (a name, or a tuple of names drawn together), each from the rows that log it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_metrics(workdir)
    logged = {k for r in rows for k in r}
    panels = [names for names in ((k,) if isinstance(k, str) else tuple(k) for k in keys)
              if any(n in logged for n in names)]
    fig, axes = plt.subplots(1, max(len(panels), 1), figsize=(3.2 * max(len(panels), 1), 2.8), squeeze=False)
    for ax, names in zip(axes[0], panels):
        for name in (n for n in names if n in logged):
            points = [(r["step"], r[name]) for r in rows if name in r]
            ax.plot(*zip(*points), marker="." if len(points) < 30 else None, label=name)
        ax.set_title(names[0])
        if len(names) > 1:
            ax.legend(fontsize=6)
        ax.set_xlabel("step")
        values = [r[n] for r in rows for n in names if n in r]
        if all(n in LOG_SCALE for n in names) and all(v > 0 for v in values):
            ax.set_yscale("log")
    fig.tight_layout()
    path = workdir / "curves.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------- the loop


def create_state(task: Task, mesh, rng: jax.Array):
    """(jitted init creating the state sharded on ``mesh``, state shardings, abstract state).

    The abstract state's leaves are ``jax.ShapeDtypeStruct`` carrying their sharding (the
    target of a checkpoint restore).
    """
    abstract, boxed = abstract_train_state(task, rng)
    shardings = state_shardings(mesh, abstract, boxed)
    abstract = jax.tree.map(
        lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract, shardings
    )
    init = jax.jit(_init_fn(task), out_shardings=shardings)
    return init, shardings, abstract


def save_checkpoint(checkpointer: Checkpointer, task: Task, step: int, state, data, config_json: str) -> None:
    """Saves checkpoint ``step``: the state, the data position and the config, and with
    ``task.policy`` the policy's own params and record (what loading a policy reads)."""
    policy = task.policy is not None
    checkpointer.save(step, state, data, config_json, force=True, policy=task.policy,
                      params=task.policy_params(state.params) if policy else None)


def check_resume(checkpointer: Checkpointer, step: int, config_json: str, task: Task, workdir: Path) -> None:
    """``ValueError`` when resuming checkpoint ``step`` would change the run: its config differs
    beyond ``run_dir.RESUMABLE``, or it trained another policy (model, inputs, tokenizer: what the
    config does not pin, e.g. the contents of an ``init.llm`` tokenizer file, must not have changed)."""
    stored = checkpointer.read_json(step, "config")
    changes = [] if stored is None else run_dir.config_changes(stored, json.loads(config_json))
    if changes:
        raise ValueError(
            f"workdir {workdir}: resuming checkpoint {step} with another config ({'; '.join(changes)}); only "
            f"{', '.join(run_dir.RESUMABLE)} may change on resume: use a new --workdir for a new run")
    stored = None if task.policy is None else checkpointer.read_json(step, "policy")
    if stored is None:
        return                                   # no policy, or a run from before policies were saved
    now = json.loads(json.dumps(task.policy))          # as it reads back from the checkpoint
    if stored != now:
        keys = sorted(k for k in stored if stored.get(k) != now.get(k))
        raise ValueError(f"workdir {workdir}: checkpoint {step} trained another policy (different: {', '.join(keys)}); "
                         "a file the run read at its start (a tokenizer, an init checkpoint) has changed: "
                         "restore it, or start a new --workdir")


class SkippedStepsError(RuntimeError):
    """A run's updates were dropped (non-finite loss, gradients or update) too many steps in a row."""


def _with_skip_streak(step: Callable[[TrainState, Batch], tuple[TrainState, Metrics]]):
    """``step`` that also maps the number of consecutive skipped steps before it to the number after it."""
    def run(state: TrainState, batch: Batch, streak: jax.Array):
        new, metrics = step(state, batch)
        return new, metrics, jnp.where(new.skipped > state.skipped, streak + 1, 0)

    return run


class SkipWatch:
    """The consecutive skipped steps of a run, against ``limit`` (``config.max_consecutive_skipped``).

    ``observe`` checks the previous step's count (that step is done or nearly: the one just started is
    not waited for); ``worth_saving`` checks the current one first. A check that finds ``limit``
    skipped steps in a row raises ``SkippedStepsError`` (nothing is saved: the latest checkpoint stays
    the latest). ``checkpoint`` is the step of the latest checkpoint (0: none).
    """

    def __init__(self, limit: int, checkpoint: int, skipped: int):
        self.limit = limit
        self.checkpoint, self._skipped_at_checkpoint = checkpoint, skipped
        self._pending: tuple[int, jax.Array] | None = None

    def observe(self, step: int, streak: jax.Array) -> None:
        if self._pending is not None:
            self._check(*self._pending)
        self._pending = (step, streak)

    def _check(self, step: int, streak: jax.Array) -> None:
        count = int(jax.device_get(streak))
        if count >= self.limit:
            self._stop(f"steps {step - count + 1}-{step}: {count} steps in a row were skipped (config."
                       f"max_consecutive_skipped is {self.limit})")

    def _stop(self, what: str) -> None:
        latest = f"checkpoint {self.checkpoint} stays the latest" if self.checkpoint else "no checkpoint was written"
        raise SkippedStepsError(
            f"{what}: their loss, gradients or update were not finite, so the params were not updated; stopping, "
            f"{latest}. Check optimizer.learning_rate, model.dtype and the data before training again")

    def worth_saving(self, step: int, state: TrainState, *, final: bool) -> bool:
        """Whether ``state`` (at ``step``) is worth a checkpoint: some step since the latest checkpoint
        updated its params (else it holds that checkpoint's params, or the initial ones). Raises when
        the current step ends ``limit`` skipped steps in a row, or ends the run (``final``) with no step
        of it ever updating the params."""
        if self._pending is not None:
            self._check(*self._pending)
            self._pending = None
        skipped = int(jax.device_get(state.skipped))
        if final and skipped == int(jax.device_get(state.step)):
            self._stop(f"steps 1-{step}: every step of the run was skipped")
        if skipped - self._skipped_at_checkpoint == step - self.checkpoint:
            log.warning("step %d: every step since %s was skipped: not saved", step,
                        f"checkpoint {self.checkpoint}" if self.checkpoint else "the start")
            return False
        self.checkpoint, self._skipped_at_checkpoint = step, skipped
        return True


def train(
    config,
    workdir: str | Path,
    task: Task,
    *,
    evaluate: Callable[[Path], dict] | None = None,
    progress: bool = True,
    devices: list | None = None,
    disconnect: bool = True,
    restart_after_damage: bool = False,
) -> dict:
    """Runs (or resumes) ``config.steps`` steps of ``task`` in ``workdir``.

    ``devices`` restricts the mesh to these devices (default: all). A workdir whose checkpoints
    were all moved aside as damaged (``runs.checkpointer``) is refused until ``restart_after_damage``
    trains it from step 0 (``--restart-after-damage``). ``config.max_consecutive_skipped`` skipped
    steps in a row stop the run with a ``SkippedStepsError``; no checkpoint is written of a state that
    only skipped steps since the previous one.

    Returns ``{"step", "last_metrics", "stopped_by", "evaluation"}``. With ``evaluate``
    (called on the workdir after the final checkpoint when ``config.eval.at_end``), its
    result is also written to ``<workdir>/evaluation.json``. The workdir must be new, empty or
    a run of this project (``runs.run_dir``); it is locked while training; a resume refuses config
    changes beyond ``run_dir.RESUMABLE``.

    With several JAX processes (``parallel.distributed``) every process calls this: process 0
    alone checks, locks and marks the workdir, writes the logs, plots and the evaluation; the
    checkpoints are written by all together. After the last step the processes disconnect and
    process 0 runs the evaluation in a child process of its own (a single-process JAX program).
    With ``disconnect=False`` (a stage trained before another run of the same processes) they stay
    connected, and ``evaluate`` runs on process 0 alone only in a single-process program.

    First the config values (``config.validate``) and the batch's split over the mesh's devices and
    the processes (``check_batch``) are checked; then ``task.prepare`` runs when the workdir holds no
    checkpoint yet; only then is the workdir touched.
    """
    workdir = Path(workdir).expanduser().resolve()
    config_lib.validate(config)
    check_batch(config, task, len(devices) if devices is not None else jax.device_count(), jax.process_count())
    if task.prepare is not None and not finished_steps(workdir):
        task.prepare()
    primary = distributed.is_primary()
    if primary:
        run_dir.check_workdir(workdir)
        workdir.mkdir(parents=True, exist_ok=True)
    distributed.barrier("workdir")
    with run_dir.RunLock(workdir) if primary else contextlib.nullcontext():
        result = _train(config, workdir, task, progress=progress and primary, devices=devices,
                        restart_after_damage=restart_after_damage)
    if jax.process_count() > 1:
        if disconnect:
            jax.distributed.shutdown()
        evaluate = functools.partial(_child_evaluation, progress=progress) if evaluate is not None and disconnect \
            else None
    if primary and read_metrics(workdir):
        plot_curves(workdir, task.curves)
    if primary and result["stopped_by"] is None and evaluate is not None and config.eval.at_end:
        result["evaluation"] = evaluate(workdir)
        (workdir / "evaluation.json").write_text(json.dumps(result["evaluation"], indent=2))
    return result


def finished_steps(workdir: str | Path) -> list[int]:
    """Steps of the finished checkpoints in ``workdir`` (none for a new or empty one), read from
    the folder names alone."""
    folder = Path(workdir).expanduser() / "checkpoints"
    if not folder.is_dir():
        return []
    return sorted(int(p.name) for p in folder.iterdir() if p.is_dir() and p.name.isdigit())


def _child_evaluation(workdir: Path, *, progress: bool = True) -> dict:
    """The task's final evaluation of ``workdir`` in a single-process child program (with progress
    bars if ``progress``)."""
    out = workdir / "evaluation.json"
    flags = [] if progress else ["--no-progress"]
    run = subprocess.run([sys.executable, "-m", "urbanvla_jax.train.evaluation", str(workdir), *flags],
                         env=distributed.single_process_env(), check=False)
    if run.returncode != 0 or not out.exists():
        raise RuntimeError(f"the final evaluation of {workdir} failed (exit code {run.returncode})")
    return json.loads(out.read_text())


def _train(config, workdir: Path, task: Task, *, progress: bool, devices, restart_after_damage: bool) -> dict:
    from tqdm import tqdm

    config_json = config_lib.to_json(config)
    mesh = mesh_lib.make_mesh(dict(config.mesh), devices)
    checkpointer = Checkpointer(workdir, keep=config.keep_checkpoints)
    try:
        resumed = checkpointer.newest_verified(restart_after_damage=restart_after_damage)
        if resumed is not None:
            check_resume(checkpointer, resumed, config_json, task, workdir)
    except ValueError:
        checkpointer.close()
        raise
    if distributed.is_primary():
        run_dir.mark(workdir)
        checkpointer.write_config(config_json)
    total = int(config.steps)
    # Outside the mesh: making the data may run other programs (a DAgger collection drives a
    # learned policy, the open-loop check collects its episodes).
    data = task.make_data()
    validate = task.make_validation() if task.make_validation and task.validate_every else None
    with mesh_lib.use_mesh(mesh):
        init, shardings, abstract = create_state(task, mesh, jax.random.key(config.seed))
        try:
            restored = checkpointer.restore(abstract, data, restart_after_damage=restart_after_damage)
            if restored is not None and restored[1] != resumed:          # a newer one did not read
                check_resume(checkpointer, restored[1], config_json, task, workdir)
        except ValueError:
            checkpointer.close()
            raise
        if restored is None:
            state, start = init(jax.random.key(config.seed)), 0
            if task.warm_start is not None:
                state = state.replace(params=task.warm_start(state.params, mesh))
        else:
            state, start = restored
            log.warning("resuming from %s at step %d", checkpointer.directory / str(start), start)
        replicated = mesh_lib.replicated(mesh)
        step_fn = None
        streak = jax.jit(lambda: jnp.zeros((), jnp.int32), out_shardings=replicated)()
        watch = SkipWatch(int(config.max_consecutive_skipped), start, int(jax.device_get(state.skipped)))
        writer = MetricsWriter(workdir)
        last: dict[str, float] = {}
        stopped_by = None
        bar = tqdm(total=total, initial=start, unit="step", disable=not progress, dynamic_ncols=True)
        try:
            with StopRequest() as stop:
                for step in range(start + 1, total + 1):
                    batch = global_batch(next(data), mesh)
                    if step_fn is None:
                        step_fn = jax.jit(
                            _with_skip_streak(task.step),
                            in_shardings=(shardings, jax.tree.map(lambda x: x.sharding, batch), replicated),
                            out_shardings=(shardings, replicated, replicated),
                            donate_argnums=0,
                        )
                    state, metrics, streak = step_fn(state, batch, streak)
                    watch.observe(step, streak)
                    done = step == total or stop.requested is not None
                    validated = validate is not None and (step % task.validate_every == 0 or done)
                    first = step == start + 1 and writer.continues
                    if step % config.log_every == 0 or done or validated or first:
                        last = {k: float(v) for k, v in jax.device_get(metrics).items()}
                        if validated:
                            last.update(validate(state.params))
                        writer.write(step, last)
                        bar.set_postfix(loss=f"{last['loss']:.4g}", refresh=False)
                    bar.update(1)
                    saved = ((step % config.checkpoint_every == 0 or done)
                             and watch.worth_saving(step, state, final=step == total))
                    if saved:
                        save_checkpoint(checkpointer, task, step, state, data, config_json)
                    if stop.requested is not None:
                        stopped_by = stop.requested
                        log.warning("%s: %s, stopping", stopped_by,
                                    f"saved checkpoint {step}" if saved else "nothing saved")
                        break
        finally:
            bar.close()
            writer.close()
            checkpointer.close()
        final_step = int(jax.device_get(state.step))
    return {"step": final_step, "last_metrics": last, "stopped_by": stopped_by, "evaluation": None}


# ----------------------------------------------------------------------------- dry run


def describe(task: Task, config, num_devices: int, rng_seed: int = 0) -> dict:
    """Abstract report of a run (``jax.eval_shape`` only, nothing allocated).

    Returns a dict with ``mesh`` (axis sizes), ``params_per_module`` (path prefix of depth
    <= 2 -> count), ``params_total``, ``params_trainable``, ``params_frozen``,
    ``tokens_per_sample``, per-device bytes ``param_bytes_per_device``,
    ``optimizer_bytes_per_device``, ``state_bytes_per_device`` (each array's shard shape on
    an abstract mesh of ``num_devices``; no devices needed) and ``loaded_bytes_per_device`` (of
    the params read from pretrained checkpoints, ``task.init_paths``), and ``init`` (the task's
    ``init_report``, None without one). A batch that does not split over ``num_devices`` in one
    process (``check_batch``) is a ``ValueError``.
    """
    shape = mesh_lib.resolve_mesh_shape(dict(config.mesh), num_devices)
    check_batch(config, task, num_devices, 1)
    mesh = AbstractMesh(shape, mesh_lib.MESH_AXES, axis_types=(AxisType.Auto,) * len(shape))
    abstract, boxed = abstract_train_state(task, jax.random.key(rng_seed))
    shardings = state_shardings(mesh, abstract, boxed)
    params = _values(boxed)
    paths = jax.tree.leaves(optim.param_paths(params))
    counts = [int(np.prod(p.shape)) for p in jax.tree.leaves(params)]
    trainable = jax.tree.leaves(optim.trainable_mask(params, task.freeze))
    per_module: dict[str, int] = {}
    for path, count in zip(paths, counts):
        parts = path.split("/")
        for key in {parts[0], "/".join(parts[:2])} if len(parts) > 2 else {parts[0]}:
            per_module[key] = per_module.get(key, 0) + count

    def shard_shape(sharding, array_shape, path) -> tuple[int, ...]:
        try:
            return sharding.shard_shape(tuple(array_shape))
        except ValueError as e:                # jax's IndivisibleError
            raise ValueError(f"mesh {dict(zip(mesh_lib.MESH_AXES, shape))}: param {path} of shape "
                             f"{tuple(array_shape)} does not split over it ({sharding.spec}); choose axis sizes "
                             "that divide the model's widths") from e

    def bytes_per_device(tree, tree_shardings) -> int:
        leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
        return sum(
            math.prod(shard_shape(s, a.shape, path_to_str(p))) * np.dtype(a.dtype).itemsize
            for (p, a), s in zip(leaves, jax.tree.leaves(tree_shardings))
        )

    param_bytes = bytes_per_device(abstract.params, shardings.params)
    loaded = set(task.init_paths)
    flat_params, flat_shardings = pytree.flatten_dict(abstract.params), pytree.flatten_dict(shardings.params)
    loaded_bytes = bytes_per_device([flat_params[p] for p in loaded], [flat_shardings[p] for p in loaded])
    opt_bytes = bytes_per_device(abstract.opt_state, shardings.opt_state)
    return {
        "mesh": dict(zip(mesh_lib.MESH_AXES, shape)),
        "params_per_module": dict(sorted(per_module.items())),
        "params_total": sum(counts),
        "params_trainable": sum(c for c, t in zip(counts, trainable) if t),
        "params_frozen": sum(c for c, t in zip(counts, trainable) if not t),
        "tokens_per_sample": task.tokens_per_sample,
        "param_bytes_per_device": param_bytes,
        "optimizer_bytes_per_device": opt_bytes,
        "state_bytes_per_device": param_bytes + opt_bytes,
        "loaded_bytes_per_device": loaded_bytes,
        "init": task.init_report,
        "flops_per_step": None if task.flops_per_sample is None else task.flops_per_sample * config.batch_size,
        "activation_bytes_per_device": None if task.activation_bytes is None else
        task.activation_bytes(-(-int(config.batch_size) // (shape[0] * shape[1]))),
        "batch_size": int(config.batch_size),
        "devices": num_devices,
    }


def format_description(report: dict, accelerator_bytes: float = 80e9, accelerator: str | None = None,
                       mfu: float = 0.4) -> str:
    """Human-readable dry-run report; with ``accelerator`` (``train.flops.ACCELERATORS``), also the
    step time and throughput on ``report["devices"]`` of its chips at model FLOP utilisation ``mfu``,
    and memory measured against its chips'."""
    if accelerator is not None:
        accelerator_bytes = flops.accelerator(accelerator)[1]
    gib = lambda b: f"{b / 2**30:.2f} GiB"  # noqa: E731
    lines = [f"mesh: {report['mesh']}", "parameters per module:"]
    lines += [f"  {name:40s} {count:>15,d}" for name, count in report["params_per_module"].items()]
    lines += [
        f"total params:      {report['params_total']:>15,d}",
        f"trainable params:  {report['params_trainable']:>15,d}",
        f"frozen params:     {report['params_frozen']:>15,d}",
        f"tokens per sample: {report['tokens_per_sample']}",
        f"per device: params {gib(report['param_bytes_per_device'])} + optimizer "
        f"{gib(report['optimizer_bytes_per_device'])} = {gib(report['state_bytes_per_device'])} "
        f"({'fits' if report['state_bytes_per_device'] < accelerator_bytes else 'does NOT fit'} "
        f"an {accelerator_bytes / 1e9:.0f} GB accelerator)",
    ]
    if report.get("activation_bytes_per_device") is not None:
        total = report["state_bytes_per_device"] + report["activation_bytes_per_device"]
        lines.append(f"per device with activations: + {gib(report['activation_bytes_per_device'])} = {gib(total)} "
                     f"({'fits' if total < accelerator_bytes else 'does NOT fit'} "
                     f"an {accelerator_bytes / 1e9:.0f} GB accelerator)")
    if accelerator is not None and report.get("flops_per_step"):
        batch, tokens = report["batch_size"], report["tokens_per_sample"]
        est = flops.step_estimate(report["flops_per_step"], batch, tokens, report["devices"], accelerator, mfu)
        lines += [f"model FLOPs per step: {report['flops_per_step']:.3e} ({batch} samples of {tokens} tokens)",
                  f"on {report['devices']} x {accelerator} at MFU {mfu:.2f}: {est['step_s']:.2f} s per step, "
                  f"{est['samples_per_s']:.1f} samples/s, {est['tokens_per_s']:,.0f} tokens/s"]
    if report.get("init"):
        lines += ["pretrained initialisation:", *(f"  {line}" for line in report["init"].splitlines()),
                  f"  per device: {gib(report['loaded_bytes_per_device'])} of the params are read from these"]
    return "\n".join(lines)
