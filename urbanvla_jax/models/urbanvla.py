"""UrbanVLA: dual vision encoder + Qwen2 decoder + action / value heads, assembled.

One sequence per sample (paper §III-B, NavFoM layout)::

    [text prefix][visual blocks, frames oldest -> newest, cameras in order][instruction tokens]
    [roadbook token, if configured][scene token, if configured][action token]

The text prefix is fixed token ids of the config (a chat format's opening turns, ``text.chat``;
empty for the presets trained from scratch).

Each (frame, camera) block is an indicator token followed by its pooled patch
tokens (fine grid for the newest frame, coarse for history). Instruction tokens
are right-padded; the action token is a learned query embedding placed after the
padding. Padded frames, cameras and tokens are removed from attention by the key
mask, and RoPE positions are ``cumsum(mask) - 1``, so padding changes neither what
the action token attends to nor its position.

Outputs: the final hidden state at the action token -> ``ActionHead`` -> trajectory
(B, N, 3) normalised; the hidden state of the last token after decoder layer
``value_layer`` -> value state (B, D) for the IQL Q / V heads; and the LM head over the
text positions for VideoQA (its cross-entropy trains the answers).

Input keys (``urbanvla_jax.keys``; built by ``policy.transforms.model_inputs``):
  images      (B, T, C, H, W, 3) uint8 RGB at ``config.image_size``;
  frame_mask  (B, T) bool, False for padded frames (before the episode start);
  frame_time  (B, T) float32 seconds relative to the newest frame (<= 0);
  azimuth     (B, C) float32 radians, camera yaw in the egocentric frame;
  camera_mask (B, C) bool;
  tokens      (B, L) int32 instruction ids, right-padded; token_mask (B, L) bool;
  roadbook    (B, R, 2) float32 the roadbook's egocentric waypoints (x forward, y left,
              metres), needed by the navigation pass when ``config.roadbook_waypoints = R > 0``
              (``models.roadbook_token``); VideoQA never reads it;
  scene       (B, F) float32 the simulator's privileged scene features, scaled to O(1), needed by
              the navigation pass when ``config.scene_features = F > 0`` (the oracle-perception
              diagnostic: one token made by the same kind of MLP as the roadbook's).
"""
from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from urbanvla_jax.keys import INPUT_KEYS, ROADBOOK_KEY, SCENE_KEY
from urbanvla_jax.models import heads
from urbanvla_jax.models.qwen2 import Qwen2Config, Qwen2Model
from urbanvla_jax.models.roadbook_token import RoadbookToken
from urbanvla_jax.models.vision import VisionConfig, VisualTokenizer
from urbanvla_jax.models.vit import ViTConfig


@dataclasses.dataclass(frozen=True)
class UrbanVLAConfig:
    """Whole-model hyper-parameters (data; JSON round-trip with ``to_dict`` / ``from_dict``).

    Attributes:
      vision: encoders, pooling grids, projector and indicator tokens.
      llm: the Qwen2 decoder.
      image_size: (H, W) pixels of the camera images the model accepts.
      num_waypoints: N trajectory waypoints predicted.
      max_frames: most frames T per sample (history + current).
      num_cameras: most cameras C per frame.
      value_layer: decoder layer whose output at the last token is the value state,
        in HF hidden-state indexing (1 .. num_layers; num_layers = final-normed).
      trajectory_scale: (3,) per-dimension scales (x m, y m, yaw rad) of the normalised
        trajectory's last waypoint (waypoint i's are i / N of them, ``heads.waypoint_scales``).
      action_head_hidden: hidden width of the action MLP.
      value_head_hidden: hidden width of the Q and V MLPs.
      roadbook_waypoints: R of the numeric roadbook token (``models.roadbook_token``);
        0 leaves the token out (the paper's text-only roadbook).
      roadbook_scale_m: metres per input unit of the roadbook token's MLP.
      scene_features: F of the scene token (the oracle-perception diagnostic); 0 leaves it out.
      walkway_fields: F of the auxiliary walkway head on the visual tokens (``heads.WalkwayHead``);
        0 leaves it out.
      text_prefix: token ids placed before the visual blocks (a chat format's opening, ``text.chat``).
    """

    vision: VisionConfig
    llm: Qwen2Config
    image_size: tuple[int, int]
    value_layer: int
    num_waypoints: int = 8
    max_frames: int = 4
    num_cameras: int = 4
    trajectory_scale: tuple[float, float, float] = (4.0, 4.0, float(np.pi))
    action_head_hidden: int = 256
    value_head_hidden: int = 256
    roadbook_waypoints: int = 0
    roadbook_scale_m: float = 10.0
    scene_features: int = 0
    walkway_fields: int = 0
    text_prefix: tuple[int, ...] = ()

    def __post_init__(self):
        object.__setattr__(self, "text_prefix", tuple(int(i) for i in self.text_prefix))
        if any(not 0 <= i < self.llm.vocab_size for i in self.text_prefix):
            raise ValueError(f"UrbanVLAConfig.text_prefix: expected ids in [0, {self.llm.vocab_size}), "
                             f"got {self.text_prefix}")
        if self.vision.llm_width != self.llm.hidden_size:
            raise ValueError(
                f"UrbanVLAConfig.vision.llm_width: expected llm.hidden_size={self.llm.hidden_size}, "
                f"got {self.vision.llm_width}"
            )
        if not 1 <= self.value_layer <= self.llm.num_layers:
            raise ValueError(
                f"UrbanVLAConfig.value_layer: expected 1..{self.llm.num_layers}, got {self.value_layer}"
            )
        if len(self.image_size) != 2 or min(self.image_size) <= 0:
            raise ValueError(f"UrbanVLAConfig.image_size: expected (H, W) > 0, got {self.image_size}")
        if len(self.trajectory_scale) != 3 or min(self.trajectory_scale) <= 0:
            raise ValueError(
                "UrbanVLAConfig.trajectory_scale: expected 3 positive scales (x m, y m, yaw rad), "
                f"got {self.trajectory_scale}"
            )
        for name in ("num_waypoints", "max_frames", "num_cameras", "action_head_hidden",
                     "value_head_hidden"):
            if getattr(self, name) <= 0:
                raise ValueError(f"UrbanVLAConfig.{name}: expected > 0, got {getattr(self, name)}")
        if self.scene_features < 0 or self.walkway_fields < 0:
            raise ValueError(f"UrbanVLAConfig.scene_features / walkway_fields: expected >= 0, got "
                             f"{self.scene_features} / {self.walkway_fields}")
        if self.roadbook_waypoints < 0 or self.roadbook_scale_m <= 0:
            raise ValueError(
                "UrbanVLAConfig.roadbook_waypoints / roadbook_scale_m: expected >= 0 / > 0, got "
                f"{self.roadbook_waypoints} / {self.roadbook_scale_m}"
            )

    def to_dict(self) -> dict:
        """Plain nested dict (JSON-serialisable)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> UrbanVLAConfig:
        """Inverse of ``to_dict`` (lists read back from JSON become tuples)."""
        data = _tuplify(data)
        vision = dict(data["vision"])
        vision["dinov2"] = ViTConfig(**vision["dinov2"])
        vision["siglip"] = ViTConfig(**vision["siglip"])
        return cls(**{**data, "vision": VisionConfig(**vision), "llm": Qwen2Config(**data["llm"])})


def _tuplify(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _tuplify(v) for k, v in value.items()}
    if isinstance(value, list):
        return tuple(_tuplify(v) for v in value)
    return value


class NavOutput(NamedTuple):
    """trajectory (B, N, 3) float32 normalised; value_state (B, D) float32; walkway (B, F)
    float32 the auxiliary head's normalised walkway fields (None without the head)."""

    trajectory: jax.Array
    value_state: jax.Array
    walkway: jax.Array | None = None


class ValueOutput(NamedTuple):
    """q (B, 2) float32 twin Q values; v (B,) float32 state value."""

    q: jax.Array
    v: jax.Array


class UrbanVLAOutput(NamedTuple):
    """Everything one forward of the navigation sequence gives.

    trajectory (B, N, 3), value_state (B, D), logits (B, L, V) over the text
    positions, q (B, 2) of (value_state, trajectory), v (B,).
    """

    trajectory: jax.Array
    value_state: jax.Array
    logits: jax.Array
    q: jax.Array
    v: jax.Array


def _is_concrete(x: Any) -> bool:
    return not isinstance(x, jax.core.Tracer)


def navigation_keys(config: UrbanVLAConfig) -> tuple[str, ...]:
    """Input keys of the navigation pass: ``INPUT_KEYS``, plus ``roadbook`` and ``scene`` when
    configured."""
    return INPUT_KEYS + ((ROADBOOK_KEY,) if config.roadbook_waypoints else ()) + (
        (SCENE_KEY,) if config.scene_features else ())


def validate_inputs(config: UrbanVLAConfig, navigation: bool = False, **inputs: Any) -> None:
    """Raises ``ValueError`` (argument, expected vs got) unless ``inputs`` fit the model.

    Shapes and dtypes are checked always (also on tracers); token id ranges when the
    ids are concrete. Keys: ``INPUT_KEYS``, and ``roadbook`` (optional; required when
    ``navigation`` and ``config.roadbook_waypoints > 0``).
    """
    required = navigation_keys(config) if navigation else INPUT_KEYS
    missing = [k for k in required if k not in inputs]
    unknown = sorted(set(inputs) - set(INPUT_KEYS) - {ROADBOOK_KEY, SCENE_KEY})
    if missing or unknown:
        raise ValueError(f"inputs: expected keys {list(required)}, missing {missing}, unknown {unknown}")
    images = inputs["images"]
    shape = tuple(np.shape(images))
    h, w = config.image_size
    if len(shape) != 6 or shape[-1] != 3:
        hint = " (channels-first? the layout is channels-last)" if len(shape) == 6 and shape[3] == 3 else ""
        raise ValueError(f"images: expected shape (B, T, C, {h}, {w}, 3), got {shape}{hint}")
    batch, frames, cameras = shape[:3]
    if shape[3:5] != (h, w):
        raise ValueError(f"images: expected (H, W) = {(h, w)} (config.image_size), got {shape[3:5]}")
    if jnp.result_type(images) != jnp.uint8:
        raise ValueError(f"images: expected dtype uint8, got {jnp.result_type(images)}")
    if not 1 <= frames <= config.max_frames:
        raise ValueError(f"images: expected 1..{config.max_frames} frames (config.max_frames), got {frames}")
    if not 1 <= cameras <= config.num_cameras:
        raise ValueError(
            f"images: expected 1..{config.num_cameras} cameras (config.num_cameras), got {cameras}"
        )
    tokens = inputs["tokens"]
    if np.ndim(tokens) != 2 or np.shape(tokens)[0] != batch:
        raise ValueError(f"tokens: expected shape ({batch}, L), got {tuple(np.shape(tokens))}")
    length = np.shape(tokens)[1]
    expected = {
        "frame_mask": (batch, frames), "frame_time": (batch, frames),
        "azimuth": (batch, cameras), "camera_mask": (batch, cameras), "token_mask": (batch, length),
    }
    for name, want in expected.items():
        got = tuple(np.shape(inputs[name]))
        if got != want:
            raise ValueError(f"{name}: expected shape {want}, got {got}")
    if ROADBOOK_KEY in inputs and config.roadbook_waypoints:
        want = (batch, config.roadbook_waypoints, 2)
        got = tuple(np.shape(inputs[ROADBOOK_KEY]))
        if got != want or not jnp.issubdtype(jnp.result_type(inputs[ROADBOOK_KEY]), jnp.floating):
            raise ValueError(
                f"roadbook: expected float waypoints of shape {want} (config.roadbook_waypoints), got "
                f"{got} {jnp.result_type(inputs[ROADBOOK_KEY])}"
            )
    if SCENE_KEY in inputs and config.scene_features:
        want, got = (batch, config.scene_features), tuple(np.shape(inputs[SCENE_KEY]))
        if got != want or not jnp.issubdtype(jnp.result_type(inputs[SCENE_KEY]), jnp.floating):
            raise ValueError(f"scene: expected float features of shape {want} (config.scene_features), got "
                             f"{got} {jnp.result_type(inputs[SCENE_KEY])}")
    for name in ("frame_mask", "camera_mask", "token_mask"):
        dtype = jnp.result_type(inputs[name])
        if not (dtype == jnp.bool_ or jnp.issubdtype(dtype, jnp.integer)):
            raise ValueError(f"{name}: expected a bool mask, got dtype {dtype}")
    for name in ("frame_time", "azimuth"):
        dtype = jnp.result_type(inputs[name])
        if not jnp.issubdtype(dtype, jnp.floating):
            raise ValueError(f"{name}: expected a float dtype, got {dtype}")
    if not jnp.issubdtype(jnp.result_type(tokens), jnp.integer):
        raise ValueError(f"tokens: expected an integer dtype, got {jnp.result_type(tokens)}")
    if _is_concrete(tokens) and np.size(tokens):
        ids = np.asarray(tokens)
        lo, hi = int(ids.min()), int(ids.max())
        vocab = config.llm.vocab_size
        if lo < 0 or hi >= vocab:
            raise ValueError(f"tokens: expected ids in [0, {vocab}), got values in [{lo}, {hi}]")


def dummy_inputs(
    config: UrbanVLAConfig, batch_size: int = 1, num_tokens: int = 8,
    num_frames: int | None = None, num_cameras: int | None = None,
) -> dict[str, np.ndarray]:
    """All-valid zero navigation inputs of the given sizes (for ``init`` / ``jax.eval_shape``)."""
    b = batch_size
    t = config.max_frames if num_frames is None else num_frames
    c = config.num_cameras if num_cameras is None else num_cameras
    h, w = config.image_size
    inputs = {
        "images": np.zeros((b, t, c, h, w, 3), np.uint8),
        "frame_mask": np.ones((b, t), bool),
        "frame_time": np.zeros((b, t), np.float32),
        "azimuth": np.zeros((b, c), np.float32),
        "camera_mask": np.ones((b, c), bool),
        "tokens": np.zeros((b, num_tokens), np.int32),
        "token_mask": np.ones((b, num_tokens), bool),
    }
    if config.roadbook_waypoints:
        inputs[ROADBOOK_KEY] = np.zeros((b, config.roadbook_waypoints, 2), np.float32)
    if config.scene_features:
        inputs[SCENE_KEY] = np.zeros((b, config.scene_features), np.float32)
    return inputs


def sequence_mask_and_positions(
    frame_mask: jax.Array, camera_mask: jax.Array, block_index: np.ndarray,
    token_mask: jax.Array, trailing_tokens: int, leading_tokens: int = 0,
) -> tuple[jax.Array, jax.Array]:
    """Key mask and RoPE positions of ``[leading][visual][text][trailing]``.

    Args:
      frame_mask: (B, T) bool; camera_mask: (B, C) bool.
      block_index: (S_vis,) int, ``t*C + c`` of each visual token.
      token_mask: (B, L) bool.
      trailing_tokens: always-valid tokens after the text (roadbook and action tokens).
      leading_tokens: always-valid tokens before the visual blocks (the text prefix).
    Returns:
      mask (B, S) bool and positions (B, S) int32 = ``cumsum(mask) - 1`` (clipped at 0),
      so valid tokens are numbered 0, 1, ... whatever padding lies between them.
    """
    frame_mask = jnp.asarray(frame_mask, bool)
    camera_mask = jnp.asarray(camera_mask, bool)
    block_valid = (frame_mask[:, :, None] & camera_mask[:, None, :]).reshape(frame_mask.shape[0], -1)
    batch = frame_mask.shape[0]
    masks = [jnp.ones((batch, int(leading_tokens)), bool)] if leading_tokens else []
    masks += [jnp.take(block_valid, jnp.asarray(block_index), axis=1), jnp.asarray(token_mask, bool)]
    if trailing_tokens:
        masks.append(jnp.ones((batch, int(trailing_tokens)), bool))
    mask = jnp.concatenate(masks, axis=1)
    positions = jnp.maximum(jnp.cumsum(mask, axis=1, dtype=jnp.int32) - 1, 0)
    return mask, positions


class UrbanVLA(nn.Module):
    """The route-conditioned VLA; methods share one set of parameters.

    Parameter subtrees: ``visual`` (encoders, projector, indicators), ``llm`` (Qwen2),
    ``action_query`` (D,), ``action_head``, ``q_head``, ``v_head``, ``roadbook_token``
    when ``config.roadbook_waypoints > 0``, ``scene_token`` when ``config.scene_features > 0`` and
    ``walkway_head`` when ``config.walkway_fields > 0``. Initialise with
    ``init`` (``__call__`` touches every parameter).
    """

    config: UrbanVLAConfig

    def setup(self):
        cfg = self.config
        self.visual = VisualTokenizer(cfg.vision)
        self.llm = Qwen2Model(cfg.llm)
        self.action_query = self.param(
            "action_query",
            nn.with_logical_partitioning(nn.initializers.normal(0.02), ("embed",)),
            (cfg.llm.hidden_size,),
            jnp.float32,
        )
        self.action_head = heads.ActionHead(cfg.num_waypoints, cfg.action_head_hidden)
        self.q_head = heads.QHead(cfg.value_head_hidden)
        self.v_head = heads.VHead(cfg.value_head_hidden)
        if cfg.roadbook_waypoints:
            self.roadbook_token = RoadbookToken(cfg.llm.hidden_size, cfg.action_head_hidden,
                                                cfg.roadbook_scale_m)
        if cfg.scene_features:
            self.scene_token = RoadbookToken(cfg.llm.hidden_size, cfg.action_head_hidden, 1.0)
        if cfg.walkway_fields:
            self.walkway_head = heads.WalkwayHead(cfg.walkway_fields, cfg.action_head_hidden)

    def _sequence(self, inputs: dict, with_action: bool):
        """Embeddings (B, S, D), key mask (B, S) bool, positions (B, S) int32, the index of the
        first instruction token (prefix + visual length), and the auxiliary walkway head's (B, F)
        fields (None without the head).

        ``with_action``: the navigation sequence (roadbook token if configured, action token).
        """
        validate_inputs(self.config, navigation=with_action, **inputs)
        dtype = self.config.llm.compute_dtype
        visual, block_index = self.visual(inputs["images"], inputs["frame_time"], inputs["azimuth"])
        batch, width = visual.shape[0], visual.shape[-1]
        prefix = self.config.text_prefix
        parts = [visual.astype(dtype), self.llm.embed(inputs["tokens"]).astype(dtype)]
        if prefix:
            embedded = self.llm.embed(jnp.asarray(prefix, jnp.int32)[None]).astype(dtype)
            parts.insert(0, jnp.broadcast_to(embedded, (batch, len(prefix), width)))
        if with_action:
            if self.config.roadbook_waypoints:
                parts.append(self.roadbook_token(inputs[ROADBOOK_KEY]).astype(dtype))
            if self.config.scene_features:
                parts.append(self.scene_token(inputs[SCENE_KEY]).astype(dtype))
            parts.append(jnp.broadcast_to(self.action_query.astype(dtype), (batch, 1, width)))
        embeds = nn.with_logical_constraint(jnp.concatenate(parts, axis=1), ("batch", "length", "embed"))
        trailing = (1 + bool(self.config.roadbook_waypoints) + bool(self.config.scene_features)) if with_action else 0
        mask, positions = sequence_mask_and_positions(
            inputs["frame_mask"], inputs["camera_mask"], block_index, inputs["token_mask"], trailing, len(prefix)
        )
        walkway = None
        if self.config.walkway_fields and with_action:
            start = len(prefix)
            walkway = self.walkway_head(visual, mask[:, start:start + visual.shape[1]])
        return embeds, mask, positions, len(prefix) + visual.shape[1], walkway

    def _navigate(self, inputs: dict):
        embeds, mask, positions, text_start, walkway = self._sequence(inputs, with_action=True)
        out = self.llm(embeds, mask, positions, return_last_token_states=True)
        action_hidden = out.last_hidden_state[:, -1]
        value_state = out.last_token_states[self.config.value_layer].astype(jnp.float32)
        nav = NavOutput(self.action_head(action_hidden), value_state, walkway)
        return nav, out.last_hidden_state, text_start

    def __call__(self, **inputs) -> UrbanVLAOutput:
        """Every output of one navigation-sequence forward (also the ``init`` entry point)."""
        nav, hidden, text_start = self._navigate(inputs)
        length = np.shape(inputs["tokens"])[1]
        logits = self.llm.logits(hidden[:, text_start:text_start + length])
        q, v = self.value(nav.value_state, nav.trajectory)
        return UrbanVLAOutput(nav.trajectory, nav.value_state, logits, q, v)

    def navigate(self, **inputs) -> NavOutput:
        """Trajectory (B, N, 3) normalised and value state (B, D) for the input batch."""
        return self._navigate(inputs)[0]

    def videoqa(self, **inputs) -> jax.Array:
        """LM logits (B, L, V) float32 at the text positions, no action token.

        ``logits[:, l]`` is the next-token distribution after ``tokens[:, :l + 1]``.
        """
        embeds, mask, positions, text_start, _ = self._sequence(inputs, with_action=False)
        out = self.llm(embeds, mask, positions)
        return self.llm.logits(out.last_hidden_state[:, text_start:])

    def q_values(self, value_state: jax.Array, action: jax.Array) -> jax.Array:
        """Twin Q (B, 2) of a stop-gradient (B, D) value state and (B, N, 3) normalised action."""
        _check_value_inputs(self.config, value_state, action)
        return self.q_head(jax.lax.stop_gradient(value_state), action)

    def state_value(self, value_state: jax.Array) -> jax.Array:
        """V (B,) of a stop-gradient (B, D) value state."""
        _check_value_inputs(self.config, value_state, None)
        return self.v_head(jax.lax.stop_gradient(value_state))

    def value(self, value_state: jax.Array, action: jax.Array) -> ValueOutput:
        """Both IQL critics: q (B, 2) = Q(s, a) and v (B,) = V(s), on the stop-gradient state."""
        return ValueOutput(self.q_values(value_state, action), self.state_value(value_state))

def _check_value_inputs(config: UrbanVLAConfig, value_state, action) -> None:
    d = config.llm.hidden_size
    shape = tuple(np.shape(value_state))
    if len(shape) != 2 or shape[1] != d:
        raise ValueError(f"value_state: expected shape (B, {d}), got {shape}")
    if action is not None:
        want = (shape[0], config.num_waypoints, 3)
        if tuple(np.shape(action)) != want:
            raise ValueError(f"action: expected shape {want}, got {tuple(np.shape(action))}")


def init_params(model: UrbanVLA, rng: jax.Array, batch_size: int = 1, num_tokens: int = 8) -> dict:
    """Boxed (logically partitioned) params of every part, from all-valid dummy inputs.

    Wrap in ``jax.eval_shape`` for shapes without allocation, or ``jax.jit`` with
    ``out_shardings`` to create them sharded.
    """
    inputs = dummy_inputs(model.config, batch_size, num_tokens)
    return model.init(rng, **inputs)["params"]
