"""A driving policy from a training run: ``load_policy(workdir)(observation) -> trajectory``.

A run stores, with every checkpoint, its policy's own two items: ``params`` (the model's params
alone: no optimizer moments, no target critic) and ``policy`` (a ``PolicyRecord``: the model
config, the ``InputSpec`` and the tokenizer). Loading reads only those, onto one device or the
shardings of a mesh, so a 7B policy needs the memory of its weights, not of its train state.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from urbanvla_jax.models import heads
from urbanvla_jax.models.urbanvla import UrbanVLA, UrbanVLAConfig, init_params
from urbanvla_jax.parallel import mesh as mesh_lib
from urbanvla_jax.policy import transforms
from urbanvla_jax.policy.runtime import RuntimePolicy
from urbanvla_jax.policy.transforms import InputSpec
from urbanvla_jax.pytree import content_sha256
from urbanvla_jax.runs.checkpointer import Checkpointer, DamagedCheckpoint
from urbanvla_jax.text.tokenizer import Tokenizer

RECORD_FORMAT = "urbanvla_jax.policy/1"


@dataclasses.dataclass(frozen=True)
class PolicyRecord:
    """What a policy is besides its params: model, input spec, tokenizer (``tokenizer.json`` text)."""

    model: UrbanVLAConfig
    inputs: InputSpec
    tokenizer_json: str

    def __post_init__(self):
        m, s = self.model, self.inputs
        pairs = {"num_frames": (s.num_frames, m.max_frames), "num_cameras": (s.num_cameras, m.num_cameras),
                 "image_size": (s.image_size, tuple(m.image_size)), "num_waypoints": (s.num_waypoints, m.num_waypoints),
                 "trajectory_scale": (s.trajectory_scale, tuple(m.trajectory_scale)),
                 "roadbook_token": (s.roadbook_token, bool(m.roadbook_waypoints)),
                 "scene_features": (s.scene_features, m.scene_features)}
        for name, (spec_value, model_value) in pairs.items():
            if spec_value != model_value:
                raise ValueError(f"policy record: inputs.{name} {spec_value} does not match the model's {model_value}")
        if s.roadbook_token and s.num_roadbook_waypoints != m.roadbook_waypoints:
            raise ValueError(f"policy record: the roadbook has {s.num_roadbook_waypoints} waypoints, the model's "
                             f"roadbook token takes {m.roadbook_waypoints}")

    @classmethod
    def create(cls, model: UrbanVLAConfig, inputs: InputSpec, tokenizer: Tokenizer) -> PolicyRecord:
        if tokenizer.vocab_size > model.llm.vocab_size:
            raise ValueError(f"policy record: the tokenizer has {tokenizer.vocab_size} ids (special tokens "
                             f"included), the model's embedding table only {model.llm.vocab_size} rows")
        if inputs.instruction == "turn_cue":
            longest = transforms.longest_turn_cue_tokens(tokenizer, inputs.chat_format, inputs.roadbook_horizon_m)
            if longest > inputs.max_tokens:
                raise ValueError(f"data.max_tokens: the longest turn-cue instruction takes {longest} tokens with "
                                 f"this tokenizer and chat format, max_tokens is {inputs.max_tokens}; expected "
                                 f"max_tokens >= {longest} (a cue is never cut)")
        return cls(model, inputs, tokenizer.to_json())

    def tokenizer(self) -> Tokenizer:
        return Tokenizer.from_json(self.tokenizer_json)

    def to_json(self) -> dict:
        return {"format": RECORD_FORMAT, "model": self.model.to_dict(), "inputs": self.inputs.to_dict(),
                "tokenizer": self.tokenizer_json}

    @classmethod
    def from_json(cls, data: dict) -> PolicyRecord:
        """Inverse of ``to_json``; a ``ValueError`` naming the field that is missing or not of the
        form ``to_json`` writes."""
        if not isinstance(data, dict) or data.get("format") != RECORD_FORMAT:
            found = data.get("format") if isinstance(data, dict) else type(data).__name__
            raise ValueError(f"policy record: expected format {RECORD_FORMAT!r}, got {found!r}")
        missing = [k for k in ("model", "inputs", "tokenizer") if k not in data]
        if missing:
            raise ValueError(f"policy record: missing {missing} (a record saved with a checkpoint has them)")
        if not isinstance(data["tokenizer"], str):
            raise ValueError(f"policy record: tokenizer: expected the tokenizer.json text, got "
                             f"{type(data['tokenizer']).__name__}")
        fields = {}
        for name, kind in (("model", UrbanVLAConfig), ("inputs", InputSpec)):
            try:
                fields[name] = kind.from_dict(data[name])
            except (KeyError, TypeError) as e:
                raise ValueError(f"policy record: {name}: not of the form {kind.__name__}.to_dict writes "
                                 f"({type(e).__name__}: {e})") from None
        return cls(fields["model"], fields["inputs"], data["tokenizer"])


def make_act(model: UrbanVLAConfig):
    """The pure act ``(params, inputs) -> (B, N, 3)`` float32 trajectory, egocentric metres /
    radians: the model's navigation pass, de-normalised."""
    module = UrbanVLA(model)

    def act(params, inputs: dict) -> jax.Array:
        trajectory = module.apply({"params": params}, **inputs, method=UrbanVLA.navigate).trajectory
        return heads.denormalize(trajectory, jnp.asarray(model.trajectory_scale, jnp.float32)).astype(jnp.float32)

    return act


def abstract_params(model: UrbanVLAConfig, mesh=None):
    """The params of ``model`` as ``jax.ShapeDtypeStruct`` leaves (no allocation), sharded on
    ``mesh`` by their logical axes when given."""
    boxed = jax.eval_shape(lambda rng: init_params(UrbanVLA(model), rng), jax.random.key(0))
    values = nn.unbox(boxed)
    if mesh is None:
        return values
    shardings = mesh_lib.tree_shardings(mesh, boxed)
    return jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), values, shardings)


def _newest_record(checkpointer: Checkpointer, field: str) -> tuple[PolicyRecord, int]:
    if not checkpointer.steps():
        raise ValueError(f"{field}: no checkpoint in {checkpointer.directory}")
    try:
        record_json, step = checkpointer.latest_json("policy")
    except ValueError as e:
        raise ValueError(f"{field}: {e} (runs trained before policies were saved with their "
                         "checkpoints have none; retrain)") from None
    try:
        return PolicyRecord.from_json(record_json), step
    except ValueError as e:
        raise ValueError(f"{field} {checkpointer.workdir}: checkpoint {step}: {e}") from None


def read_record(workdir: str | Path, *, field: str = "workdir") -> tuple[PolicyRecord, int]:
    """(record, step) of the newest checkpoint of a run with a policy; no arrays are read."""
    checkpointer = Checkpointer(workdir, read_only=True, async_save=False, field=field)
    try:
        return _newest_record(checkpointer, field)
    finally:
        checkpointer.close()


def restore(workdir: str | Path, mesh=None, *, field: str = "workdir") -> tuple[PolicyRecord, Any, int]:
    """(record, params, step) of the newest checkpoint of a run with a policy, reading the
    ``params`` and ``policy`` items only; params on ``mesh`` (default: the first device)."""
    checkpointer = Checkpointer(workdir, read_only=True, async_save=False, field=field)
    try:
        record, step = _newest_record(checkpointer, field)
        mesh = mesh or mesh_lib.make_mesh({"data": 1}, jax.devices()[:1])
        try:
            params = checkpointer.restore_item(step, "params", abstract_params(record.model, mesh))
        except DamagedCheckpoint as e:
            raise DamagedCheckpoint(f"{field} {checkpointer.workdir}: checkpoint {step} is damaged: {e}; a policy "
                                    "loads from a checkpoint whose files match its digest only: restore the run's "
                                    "files from a copy, or train again") from None
    finally:
        checkpointer.close()
    return record, params, step


class CheckpointPolicy(RuntimePolicy):
    """A run's policy: its record and params, the act jit-compiled once (reused every step)."""

    def __init__(self, record: PolicyRecord, params, *, source: dict | None = None):
        self.record, self.params = record, params
        act = jax.jit(make_act(record.model))
        super().__init__(record.inputs, record.tokenizer(), lambda inputs: np.asarray(act(params, inputs)),
                         source=source)


def load_policy(workdir: str | Path) -> CheckpointPolicy:
    """The policy of the newest checkpoint of training run ``workdir`` (SFT or RFT); its
    ``source`` is ``{"kind": "checkpoint", "run": workdir, "step": the restored step, "sha256": the
    params' content digest (``pytree.content_sha256``)}``: the model's identity, whatever folder
    or step names it."""
    record, params, step = restore(workdir)
    return CheckpointPolicy(record, params, source={"kind": "checkpoint", "run": str(workdir), "step": int(step),
                                                    "sha256": content_sha256(params)})

