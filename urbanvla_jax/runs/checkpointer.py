"""Checkpoints of a training run: orbax CheckpointManager in ``<workdir>/checkpoints``.

Each step directory holds these items: ``state`` (the TrainState pytree, sharded arrays),
``data`` (the grain iterator state, so a resumed run sees exactly the batches an
uninterrupted run would), ``config`` (the resolved config as JSON), and, for a policy,
``params`` (the policy's params alone, so that driving never reads optimizer moments) and
``policy`` (JSON: the model config, the input spec and the tokenizer; ``urbanvla_jax.policy``).
Saves are asynchronous; the manager keeps the last ``keep`` steps. ``<workdir>/config.json``
always holds the config of the latest run on the workdir.

Checkpoints are checked, not trusted: the sha256 of every file of a step goes to its
``digest.json`` as part of its commit (written into orbax's temporary directory just before the
rename that makes the step appear), so a step is there with its digest or not at all; a restore
verifies it first. A checkpoint that fails the check, has no digest (unverified) or does not read
is moved aside, whole, to ``<workdir>/checkpoints_damaged/`` (never deleted), and the run falls
back to the previous one. A workdir left without any checkpoint that way refuses to train, on this
invocation and every later one, until a restart over them is asked for (``restart_after_damage``).
"""
from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import shutil
import signal
import threading
import time
from pathlib import Path
from typing import Any

import grain
import jax
import orbax.checkpoint as ocp

from urbanvla_jax.parallel import distributed
from urbanvla_jax.pytree import path_to_str

log = logging.getLogger(__name__)


def _leaf_shapes(tree) -> dict[str, tuple[int, ...]]:
    """'/'-joined path -> shape of every array-like leaf (dataclass fields and dict keys alike)."""
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {path_to_str(p): tuple(getattr(x, "shape", ())) for p, x in flat}


# Orbax writes a replicated array in slices, one per replica, cut out by a jitted slice per array
# and replica: on a mesh of small arrays that is hundreds of compilations per save (7 s for the
# tiny model on 8 CPU devices). Below this size one replica writes the whole array instead.
REPLICA_PARALLEL_MIN_BYTES = 64 << 20
ocp.type_handlers.register_type_handler(
    jax.Array, ocp.type_handlers.ArrayHandler(min_slice_bytes_for_replica_parallel=REPLICA_PARALLEL_MIN_BYTES),
    override=True)

DIGEST = "digest.json"
DIGESTS = "checkpoint_digests"          # where checkpoints of earlier versions keep their digests
DAMAGED = "checkpoints_damaged"
ACKNOWLEDGED = "acknowledged.json"      # in DAMAGED: the entries a run was restarted over
# Files of a step directory that orbax rewrites in its commit, after the digest is taken: its step
# metadata (timestamps; a restore reads the items without it) and its commit marker.
COMMIT_RECORDS = ("_CHECKPOINT_METADATA", "commit_success.txt")
RESTART_FLAG = "--restart-after-damage"


def _rescaled_index(value: int, written_by: int, read_by: int, folder: Path) -> int:
    total = int(value) * written_by
    if total % read_by:
        raise ValueError(f"{folder}: {total} samples read so far do not split over {read_by} processes")
    return total // read_by


def _digested(name: str) -> bool:
    return name not in (DIGEST, *COMMIT_RECORDS)


def step_digest(step_dir: Path) -> dict[str, str]:
    """sha256 of every file under a checkpoint's step directory (but its digest and orbax's commit
    records), by relative path."""
    digests = {}
    for path in sorted(p for p in Path(step_dir).rglob("*") if p.is_file()):
        name = str(path.relative_to(step_dir))
        if _digested(name):
            with open(path, "rb") as f:
                digests[name] = hashlib.file_digest(f, "sha256").hexdigest()
    return digests


def saved_digest(step_dir: Path) -> dict[str, str] | None:
    """The digest committed with the checkpoint in ``step_dir`` (or, for a checkpoint of an earlier
    version, ``<workdir>/checkpoint_digests/<step>.json``); None when it has none."""
    step_dir = Path(step_dir)
    for path in (step_dir / DIGEST, step_dir.parent.parent / DIGESTS / f"{step_dir.name}.json"):
        if path.is_file():
            return {k: v for k, v in json.loads(path.read_text()).items() if _digested(k)}
    return None


def _write_digest(step_dir: Path) -> None:
    (step_dir / DIGEST).write_text(json.dumps(step_digest(step_dir)))


class DigestedCommit(ocp.path.atomicity.AtomicRenameTemporaryPath):
    """Orbax's commit by atomic rename, writing a step's ``digest.json`` into its temporary
    directory just before the rename (on the primary process, once every process has written)."""

    async def finalize(self):
        tmp, final = Path(self.get()), Path(self.get_final())
        if final.name.isdigit():                 # a step directory, not one of its items
            await asyncio.to_thread(_write_digest, tmp)
        await super().finalize()


class DamagedCheckpoint(ValueError):
    """A checkpoint's files differ from the digest written when it was saved, or it has no digest."""


class ModelShapeError(ValueError):
    """The workdir's checkpoint was written by a model of another shape."""


def _check_shapes(workdir: Path, step: int, saved: dict, wanted: dict) -> None:
    missing = sorted(set(wanted) - set(saved))
    extra = sorted(set(saved) - set(wanted))
    differing = [(k, saved[k], wanted[k]) for k in sorted(set(saved) & set(wanted)) if saved[k] != wanted[k]]
    if not (missing or extra or differing):
        return
    detail = []
    if differing:
        k, s, w = differing[0]
        detail.append(f"{len(differing)} arrays differ in shape, e.g. {k}: checkpoint {s} vs model {w}")
    if missing:
        detail.append(f"{len(missing)} arrays missing from the checkpoint, e.g. {missing[0]}")
    if extra:
        detail.append(f"{len(extra)} unexpected arrays in the checkpoint, e.g. {extra[0]}")
    raise ModelShapeError(
        f"workdir {workdir}: checkpoint {step} is of a different model shape than the "
        f"configured one ({'; '.join(detail)}); use another --workdir or the matching config"
    )


class Checkpointer:
    """Saves and restores (train state, data iterator, config) under ``<workdir>/checkpoints``.

    Args:
      workdir: the run's directory.
      keep: number of most recent checkpoints kept.
      async_save: write in a background thread after the arrays are copied to host.
      read_only: open an existing run to read (nothing is created; a missing
        ``<workdir>/checkpoints`` is a ``ValueError`` naming ``field``).
      field: the option that named ``workdir``, for error messages.
    """

    def __init__(self, workdir: str | Path, *, keep: int = 3, async_save: bool = True,
                 read_only: bool = False, field: str = "workdir"):
        if keep < 1:
            raise ValueError(f"keep: expected >= 1, got {keep}")
        self.workdir = Path(workdir).expanduser().resolve()
        self.directory = self.workdir / "checkpoints"
        self.read_only = read_only
        if read_only and not self.directory.is_dir():
            raise ValueError(f"{field}: no checkpoint in {self.directory} (not a training run's directory)")
        self.manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(
                max_to_keep=None if read_only else keep, enable_async_checkpointing=async_save,
                create=not read_only, read_only=read_only, save_interval_steps=0 if read_only else 1,
                temporary_path_class=DigestedCommit,
            ),
            # Named handlers, so that a fresh process can read metadata before any save.
            item_handlers={
                "state": ocp.StandardCheckpointHandler(),
                "data": grain.checkpoint.CheckpointHandler(),
                "config": ocp.JsonCheckpointHandler(),
                "params": ocp.StandardCheckpointHandler(),
                "policy": ocp.JsonCheckpointHandler(),
            },
        )
        self._verified: set[int] = set()
        self._unusable: set[int] = set()         # moved aside (or, where this process may not move, to be)

    def steps(self) -> list[int]:
        """Steps of the finished checkpoints, oldest first."""
        return sorted(self.manager.all_steps())

    def write_config(self, config_json: str) -> None:
        """Writes the resolved config beside the checkpoints (``<workdir>/config.json``)."""
        self.workdir.mkdir(parents=True, exist_ok=True)
        (self.workdir / "config.json").write_text(config_json)

    def save(self, step: int, state, data_iterator, config_json: str, *, params=None,
             policy: dict | None = None, force: bool = False) -> bool:
        """Starts saving ``state`` (and the iterator position, and the config) as ``step``;
        ``params`` and ``policy`` (JSON-able), when given, as the policy's own items."""
        items: dict[str, Any] = {
            "state": ocp.args.StandardSave(state),
            "config": ocp.args.JsonSave(json.loads(config_json)),
        }
        if data_iterator is not None:
            items["data"] = grain.checkpoint.CheckpointSave(data_iterator)
        if params is not None:
            items["params"] = ocp.args.StandardSave(params)
        if policy is not None:
            items["policy"] = ocp.args.JsonSave(policy)
        self._unusable.discard(step)
        return self.manager.save(step, args=ocp.args.Composite(**items), force=force)

    def _legacy_digest_path(self, step: int) -> Path:
        return self.workdir / DIGESTS / f"{step}.json"

    def verify(self, step: int) -> None:
        """``DamagedCheckpoint`` naming the first file of checkpoint ``step`` whose bytes changed
        since it was saved, or saying that it has no digest (unverified)."""
        if step in self._verified:
            return
        step_dir = self.directory / str(step)
        saved = saved_digest(step_dir)
        if saved is None:
            raise DamagedCheckpoint(f"{step_dir} has no digest ({DIGEST}): it is unverified")
        now = step_digest(step_dir)
        for name in sorted(set(saved) | set(now)):
            if saved.get(name) != now.get(name):
                what = "missing" if name not in now else "unexpected" if name not in saved else "altered"
                raise DamagedCheckpoint(f"{step_dir / name} is {what} since the checkpoint was saved")
        self._verified.add(step)

    def newest_verified(self, *, restart_after_damage: bool = False) -> int | None:
        """The newest checkpoint that passes ``verify``, each newer one moved aside (``quarantine``);
        None when there is none. With no checkpoint left and checkpoints moved aside that no
        restart was asked over, a ``ValueError`` saying so, unless ``restart_after_damage`` (then
        those are acknowledged in ``checkpoints_damaged/acknowledged.json`` and the run starts over)."""
        damaged = []
        for step in reversed(self.steps()):
            if step in self._unusable:
                continue
            try:
                self.verify(step)
            except (OSError, ValueError) as e:    # DamagedCheckpoint, or a digest that does not read
                self.quarantine(step, e)
                damaged.append(step)
                continue
            return step
        self._refuse_after_damage(damaged, restart_after_damage)
        return None

    def _refuse_after_damage(self, damaged: list[int], restart: bool) -> None:
        folder = self.workdir / DAMAGED
        entries = sorted(p.name for p in folder.iterdir() if p.is_dir()) if folder.is_dir() else []
        acknowledged_path = folder / ACKNOWLEDGED
        acknowledged = json.loads(acknowledged_path.read_text()) if acknowledged_path.is_file() else []
        unacknowledged = [e for e in entries if e not in acknowledged]
        if not (damaged or unacknowledged):
            return
        if restart:
            log.warning("workdir %s: no usable checkpoint; training from step 0 (%s), the checkpoints in %s stay",
                        self.workdir, RESTART_FLAG, folder)
            if not self.read_only and distributed.is_primary():
                tmp = acknowledged_path.with_suffix(".tmp")
                tmp.write_text(json.dumps(entries))
                tmp.replace(acknowledged_path)
            return
        found = (f"none of the checkpoints {sorted(damaged)} is readable (moved to {folder})" if damaged else
                 f"every checkpoint of this run was moved to {folder} as damaged or unverified ({unacknowledged})")
        raise ValueError(
            f"workdir {self.workdir}: {found}; the run does not restart from scratch on its own: pass "
            f"{RESTART_FLAG} to train from step 0 (they stay there), use another --workdir, or move them back")

    def quarantine(self, step: int, error: Exception) -> None:
        """Moves checkpoint ``step`` (and its digest) aside to ``checkpoints_damaged/`` and forgets it;
        in a read-only checkpointer only warns."""
        self._verified.discard(step)
        self._unusable.add(step)
        if self.read_only or not distributed.is_primary():
            self._warn_unreadable(step, error)
            return
        target = self.workdir / DAMAGED / f"{step}-{time.strftime('%Y%m%dT%H%M%S')}"
        target.parent.mkdir(exist_ok=True)
        shutil.move(str(self.directory / str(step)), str(target))
        legacy = self._legacy_digest_path(step)
        if legacy.exists() and not (target / DIGEST).exists():
            shutil.move(str(legacy), str(target / DIGEST))
        self.manager.reload()
        log.warning("checkpoint %s is unusable (%s: %s); moved to %s, falling back to the previous one",
                    self.directory / str(step), type(error).__name__, error, target)

    def check_compatible(self, step: int, abstract_state) -> None:
        """ValueError when checkpoint ``step`` holds arrays of other shapes than ``abstract_state``."""
        _check_shapes(self.workdir, step, self._saved_shapes(step), _leaf_shapes(abstract_state))

    def _saved_shapes(self, step: int) -> dict[str, tuple[int, ...]]:
        metadata = self.manager.item_metadata(step)["state"]
        if metadata is None:
            raise FileNotFoundError(f"no readable state metadata in {self.directory / str(step)}")
        return _leaf_shapes(metadata.tree)

    def restore(self, abstract_state, data_iterator, *, restart_after_damage: bool = False):
        """Restores the newest verified, readable checkpoint; returns ``(state, step)`` or ``None``.

        ``abstract_state`` is a pytree of ``jax.ShapeDtypeStruct`` with shardings (arrays come
        back placed as the state will be used); ``data_iterator`` is moved in place to the saved
        position. A checkpoint that is damaged, unverified or fails to read is moved aside with a
        warning naming it, falling back to the previous one; one of another model shape is a
        ``ModelShapeError``; none left is ``newest_verified``'s.
        """
        wanted = _leaf_shapes(abstract_state)
        while (step := self.newest_verified(restart_after_damage=restart_after_damage)) is not None:
            try:
                saved = self._saved_shapes(step)
            except Exception as e:  # noqa: BLE001 -- any read failure means "unusable checkpoint"
                self.quarantine(step, e)
                continue
            _check_shapes(self.workdir, step, saved, wanted)
            try:
                restored = self._read(step, abstract_state, data_iterator)
            except Exception as e:  # noqa: BLE001 -- any read failure means "unusable checkpoint"
                self.quarantine(step, e)
                continue
            return restored, step
        return None

    def _read(self, step: int, abstract_state, data_iterator):
        items: dict[str, Any] = {"state": ocp.args.StandardRestore(abstract_state)}
        rescaled = None if data_iterator is None else self._data_state_of_other_process_count(step)
        if data_iterator is not None and rescaled is None:
            items["data"] = grain.checkpoint.CheckpointRestore(data_iterator)
        restored = self.manager.restore(step, args=ocp.args.Composite(**items))
        if rescaled is not None:
            data_iterator.set_state(rescaled)
        return restored["state"]

    def _data_state_of_other_process_count(self, step: int) -> dict | None:
        """The data position of checkpoint ``step`` for this process when it was written by another
        number of processes (None when written by as many as now).

        The pipeline (``data.pipeline``) gives process ``p`` of ``n`` every ``n``-th sample of one
        global stream, so each process's ``next_index`` is (global samples so far) / ``n``: written
        by ``m`` processes, it is rescaled by ``m / n``.
        """
        index, count = jax.process_index(), jax.process_count()
        folder = self.directory / str(step) / "data"
        if not folder.is_dir() or (folder / f"process_{index}-of-{count}.json").exists():
            return None
        written = sorted(folder.glob("process_0-of-*.json"))
        if not written:
            raise FileNotFoundError(f"{folder}: no data position for process {index} of {count}")
        saved = int(written[0].stem.rsplit("-", 1)[1])
        state = json.loads(written[0].read_text())

        def rescale(node):
            if isinstance(node, dict):
                return {k: _rescaled_index(v, saved, count, folder) if k == "next_index" else rescale(v)
                        for k, v in node.items()}
            if isinstance(node, list):
                return [rescale(v) for v in node]
            return node

        log.warning("checkpoint %s was written by %d processes, resumed by %d: data positions rescaled",
                    self.directory / str(step), saved, count)
        return rescale(state)

    def _warn_unreadable(self, step: int, error: Exception) -> None:
        log.warning(
            "checkpoint %s is unreadable (%s: %s); falling back to the previous one",
            self.directory / str(step), type(error).__name__, error,
        )

    def read_json(self, step: int, item: str = "config") -> dict | None:
        """The JSON item ``item`` (``config`` or ``policy``) of checkpoint ``step``; None when it
        was written without it (an older run)."""
        if not (self.directory / str(step) / item).is_dir():
            return None
        return self.manager.restore(step, args=ocp.args.Composite(**{item: ocp.args.JsonRestore()}))[item]

    def latest_json(self, item: str = "config") -> tuple[dict, int]:
        """(JSON item, its step) of the newest readable checkpoint holding ``item``
        (``config`` or ``policy``)."""
        for step in reversed(self.steps()):
            try:
                found = self.read_json(step, item)
            except Exception as e:  # noqa: BLE001 -- any read failure means "unusable checkpoint"
                self._warn_unreadable(step, e)
                continue
            if found is not None:
                return found, step
        raise ValueError(f"workdir {self.workdir}: no readable checkpoint with a {item!r} item in {self.directory}")

    def restore_item(self, step: int, item: str, abstract_tree):
        """The array item ``item`` (``state`` or ``params``) of checkpoint ``step``, read onto the
        shardings of ``abstract_tree`` (``jax.ShapeDtypeStruct`` leaves) and nothing else;
        ``ModelShapeError`` when the saved arrays are of other shapes."""
        self.verify(step)
        metadata = self.manager.item_metadata(step)[item]
        if metadata is None:
            raise FileNotFoundError(f"no {item!r} item in {self.directory / str(step)}")
        _check_shapes(self.workdir, step, _leaf_shapes(metadata.tree), _leaf_shapes(abstract_tree))
        restored = self.manager.restore(step, args=ocp.args.Composite(**{item: ocp.args.StandardRestore(abstract_tree)}))
        return restored[item]

    def wait(self) -> None:
        """Blocks until pending asynchronous saves are on disk (with their digests)."""
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.wait()
        self.manager.close()


class StopRequest:
    """Turns SIGTERM / SIGINT into a flag the training loop polls (then saves and stops).

    A second signal of the same kind while the flag is set gets the previous handler
    (so a double Ctrl-C still interrupts immediately).
    """

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self):
        self.requested: str | None = None
        self._previous: dict[int, Any] = {}

    def _handle(self, signum, frame):
        if self.requested is not None:
            previous = self._previous.get(signum)
            if callable(previous):
                previous(signum, frame)
            return
        self.requested = signal.Signals(signum).name

    def __enter__(self) -> "StopRequest":
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()
