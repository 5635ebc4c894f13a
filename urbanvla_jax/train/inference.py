"""A driving policy from a training run: ``load_policy(workdir)(observation) -> trajectory``.

Per decision, for each environment in the batch: keep the camera history (the model's T
frames, ``data.frame_stride`` decisions apart), build the roadbook from the nav-app route at
the (GNSS) pose, tokenize it exactly as training did, run the model's navigation pass (one
jit-compiled function, reused for every step) and de-normalise the trajectory to metres and
radians in the egocentric frame (x forward, y left, yaw CCW).
"""
from __future__ import annotations

import math
from pathlib import Path

import jax
import numpy as np

from urbanvla_jax.models import heads
from urbanvla_jax.models.urbanvla import ROADBOOK_KEY, UrbanVLA, UrbanVLAConfig


class CheckpointPolicy:
    """Closed-loop policy around trained params (the ``evaluate.Policy`` protocol).

    Args:
      model_config: the model.
      params: its params (unboxed pytree).
      max_tokens: instruction length L used in training.
      frame_stride: decisions between history frames used in training.
      decision_dt_s: seconds between decisions (0.5 at 2 Hz).
      azimuths: (C,) camera azimuths, radians, in the observation's camera order.
      roadbook_horizon_m, roadbook_step_m: roadbook settings used in training.
      tokenizer: text tokenizer (default: the bundled one).
    """

    def __init__(
        self,
        model_config: UrbanVLAConfig,
        params,
        *,
        max_tokens: int,
        frame_stride: int = 1,
        decision_dt_s: float = 0.5,
        azimuths=(0.0, math.pi / 2, -math.pi / 2, math.pi),
        roadbook_horizon_m: float = 40.0,
        roadbook_step_m: float = 2.0,
        tokenizer=None,
    ):
        from urbanvla_jax.text.tokenizer import Tokenizer

        if len(azimuths) > model_config.num_cameras:
            raise ValueError(
                f"azimuths: the model takes at most {model_config.num_cameras} cameras, got {len(azimuths)}"
            )
        self.config = model_config
        self.params = params
        self.max_tokens = int(max_tokens)
        self.frame_stride = int(frame_stride)
        self.decision_dt_s = float(decision_dt_s)
        self.azimuths = np.asarray(azimuths, np.float32)
        self.roadbook_horizon_m = roadbook_horizon_m
        self.roadbook_step_m = roadbook_step_m
        self.tokenizer = tokenizer or Tokenizer.default()
        model = UrbanVLA(model_config)
        self._navigate = jax.jit(
            lambda p, inputs: model.apply({"params": p}, **inputs, method=UrbanVLA.navigate).trajectory
        )
        self._history: np.ndarray | None = None
        self._valid: np.ndarray | None = None

    def reset(self, batch_size: int) -> None:
        """Forgets the camera history (new episodes in all ``batch_size`` slots)."""
        t, c = self.config.max_frames, len(self.azimuths)
        h, w = self.config.image_size
        span = (t - 1) * self.frame_stride + 1
        self._history = np.zeros((batch_size, span, c, h, w, 3), np.uint8)
        self._valid = np.zeros((batch_size, span), bool)

    def _instruction(self, nav_route: np.ndarray, length: int, pose: np.ndarray) -> dict[str, np.ndarray]:
        """tokens (L,), token_mask (L,) and roadbook (R, 2) metres of one episode, as in training."""
        from urbanvla_jax.data.pipeline import roadbook_inputs

        return roadbook_inputs(nav_route[: max(int(length), 2)], pose, self.tokenizer, max_tokens=self.max_tokens,
                               horizon_m=self.roadbook_horizon_m, step_m=self.roadbook_step_m)

    def inputs(self, observation) -> dict[str, np.ndarray]:
        """Model inputs for a batched observation (advances the camera history)."""
        from urbanvla_jax.data.pipeline import resize_images

        images = np.asarray(jax.device_get(observation.images))
        if images.ndim != 5 or images.shape[1] != len(self.azimuths):
            raise ValueError(
                f"observation.images: expected (B, {len(self.azimuths)}, H, W, 3), got {images.shape}"
            )
        batch = images.shape[0]
        if self._history is None or self._history.shape[0] != batch:
            self.reset(batch)
        self._history = np.roll(self._history, -1, axis=1)
        self._valid = np.roll(self._valid, -1, axis=1)
        self._history[:, -1] = resize_images(images, tuple(self.config.image_size))
        self._valid[:, -1] = True
        t = self.config.max_frames
        picks = np.arange(t) * self.frame_stride
        pose = np.asarray(jax.device_get(observation.gnss_pose), np.float64)
        routes = np.asarray(jax.device_get(observation.nav_route), np.float64)
        lengths = np.asarray(jax.device_get(observation.nav_route_len))
        instructions = [self._instruction(routes[b], lengths[b], pose[b]) for b in range(batch)]
        c = len(self.azimuths)
        inputs = {
            "images": self._history[:, picks],
            "frame_mask": self._valid[:, picks],
            "frame_time": np.broadcast_to(
                -(t - 1 - np.arange(t, dtype=np.float32)) * self.frame_stride * self.decision_dt_s, (batch, t)
            ).astype(np.float32),
            "azimuth": np.broadcast_to(self.azimuths, (batch, c)).copy(),
            "camera_mask": np.ones((batch, c), bool),
        }
        keys = ("tokens", "token_mask") + ((ROADBOOK_KEY,) if self.config.roadbook_waypoints else ())
        return {**inputs, **{k: np.stack([one[k] for one in instructions]) for k in keys}}

    def __call__(self, observation) -> np.ndarray:
        """(B, N, 3) egocentric trajectory (x m, y m, yaw rad) for a batched observation."""
        trajectory = self._navigate(self.params, self.inputs(observation))
        return np.asarray(heads.denormalize(trajectory, self.config.trajectory_scale))


def load_policy(workdir: str | Path) -> CheckpointPolicy:
    """The policy of the latest readable checkpoint in ``workdir`` and the config it was trained with."""
    from urbanvla_jax.parallel import mesh as mesh_lib
    from urbanvla_jax.train import loop, sft

    mesh = mesh_lib.make_mesh({"data": 1}, jax.devices()[:1])
    config, params = loop.restore_params(workdir, mesh)
    params = getattr(loop.task_module(config), "policy_params", lambda p: p)(params)
    return CheckpointPolicy(
        sft.model_config(config), params,
        max_tokens=config.data.max_tokens, frame_stride=config.data.frame_stride,
    )
