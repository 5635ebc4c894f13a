"""Perception pretraining on the simulator: the vision encoders learn the walkway before SFT.

Trains a preset's two ViT towers (DINOv2-style and SigLIP-style) with light heads on frames of
train-split worlds rendered on the fly with privileged labels: per-patch semantic classes and
depth, per-frame walkway geometry (``models.perception``, ``data.perception``). An SFT run
starts from the result with ``--config.init.vision=perception.py:small``, which trains this stage
first or reuses it from the cache.

    python -m urbanvla_jax.train --config configs/perception.py[:tiny|small] [--workdir DIR]

``get_config(arg)`` with ``arg`` in ``tiny`` (tests: seconds) or ``small`` (default: the encoders
of the ``small`` preset, a few minutes on 2 CPU cores).
"""
import ml_collections

SIZES = ("tiny", "small")
DEFAULT_SIZE = "small"


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    """Perception config for model size ``arg`` (default ``small``); locked: unknown keys are errors."""
    size = arg or DEFAULT_SIZE
    if size not in SIZES:
        raise ValueError(f"configs/perception.py: unknown size {size!r}; valid sizes are {list(SIZES)}")
    steps, batch, scenes = {"tiny": (4, 8, 2), "small": (1000, 32, 48)}[size]
    config = ml_collections.ConfigDict(
        {
            "name": "perception" if size == DEFAULT_SIZE else f"perception_{size}",
            "task": "perception",
            "seed": 0,
            # The preset whose vision encoders are trained (its image size and patch grid); the
            # other model keys are those of configs/sft.py, so that the encoders fit an SFT run.
            "model": {"preset": size, "dtype": "", "llm_layers": 0, "vision_layers": 0},
            "optimizer": {
                "learning_rate": 3e-3 if size == "tiny" else 1e-3,
                "warmup_steps": 2 if size == "tiny" else 50,
                "end_lr_ratio": 0.1,
                "weight_decay": 0.01,
                "b1": 0.9,
                "b2": 0.95,
                "eps": 1e-8,
                "clip_norm": 1.0,
                "lr_multipliers": (),
                "freeze": (),
            },
            "loss": {
                # Weights of the heads' losses: soft cross-entropy of the patch classes, L1 of
                # the patch log depth, MSE of the normalised walkway geometry.
                "semantic": 1.0,
                "depth": 1.0,
                "geometry": 3.0,
            },
            "data": {
                # data.perception.FrameConfig: scenes are episodes of the train split (seeds
                # scene_seed ..), every socialnav_every-th with pedestrians.
                "scenes": scenes,
                "scene_seed": 0,
                "socialnav_every": 2,
                "frames_per_group": 4 if size == "tiny" else 8,
                "lateral_m": 2.5,             # offsets across the corridor, uniform in +-
                "heading_rad": 0.6,           # heading off the route, uniform in +-
                "corner_fraction": 0.3,       # share of frames within corner_window_m of a corner
                "corner_window_m": 8.0,
                "read_threads": 0,
                "prefetch_buffer": 0,
            },
            "steps": steps,
            "batch_size": batch,              # frames (of all cameras) per step
            "log_every": 1 if size == "tiny" else 25,
            "checkpoint_every": 2 if size == "tiny" else 500,
            "keep_checkpoints": 2,
            "max_consecutive_skipped": 20,    # dropped updates in a row that stop the run
            "mesh": {"data": -1, "fsdp": 1, "tensor": 1},
            "eval": {
                # After training: the linear probe of the walkway (train.probe) on held-out
                # frames, written to <workdir>/evaluation.json.
                "at_end": True,
                "train_groups": 4 if size == "tiny" else 96,    # probe fit: train-split scenes
                "heldout_groups": 4 if size == "tiny" else 64,  # probe score: test-split scenes
                "heldout_scenes": 2 if size == "tiny" else 24,
                "heldout_seed": 10_000,
            },
        }
    )
    config.lock()
    return config
