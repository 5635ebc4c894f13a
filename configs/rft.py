"""Reinforcement fine-tuning with Implicit Q-Learning (paper §III-C "RFT", Table III).

Starts from an SFT run (``init_from``) and trains V, twin Q and the policy (backbone + action
head) on an offline dataset that aggregates expert, perturbed-expert and SFT-policy rollouts
with per-step reward terms, r = 0.5·Δcompletion − 1·collision − 1·deviation.

    python -m urbanvla_jax.train --config configs/rft.py[:tiny|small|navfom7b] \
        --config.init_from=runs/sft [--workdir DIR] [--config.iql.beta=3.0 ...]

Everything not set here is the SFT config of the same size (model, mesh, data cache, eval).
"""
import importlib.util
import pathlib

import ml_collections

_spec = importlib.util.spec_from_file_location("_urbanvla_sft_config", pathlib.Path(__file__).with_name("sft.py"))
sft = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(sft)

TARGET_Q = r"^target_q_head/"     # written only by the Polyak update


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    """RFT config for model size ``arg`` (default ``small``); locked: unknown keys are errors."""
    size = arg or sft.DEFAULT_SIZE
    if size not in sft.SIZES:
        raise ValueError(f"configs/rft.py: unknown size {size!r}; valid sizes are {list(sft.SIZES)}")
    config = sft.get_config(size)
    config.unlock()
    config.name = "rft" if size == sft.DEFAULT_SIZE else f"rft_{size}"
    config.task = "rft"
    # SFT run whose latest checkpoint initialises the model ("" = from scratch, for tests).
    config.init_from = "runs/sft" if size == sft.DEFAULT_SIZE else f"runs/sft_{size}"
    config.iql = ml_collections.ConfigDict({
        "expectile": 0.7,            # τ of the expectile regression of V
        "beta": 3.0,                 # AWR inverse temperature
        "discount": 0.99,            # γ
        "max_weight": 100.0,         # AWR weight clip
        "target_update_rate": 0.005,  # Polyak τ of the target Q
    })
    config.steps, config.batch_size = {"tiny": (4, 4), "small": (600, 8), "navfom7b": (5000, 128)}[size]
    config.optimizer.learning_rate = {"tiny": 1e-3, "small": 1e-4, "navfom7b": 5e-6}[size]
    config.optimizer.warmup_steps = {"tiny": 1, "small": 10, "navfom7b": 100}[size]
    # Value heads train now; the target copy and (7B) the vision encoders do not.
    config.optimizer.freeze = (TARGET_Q, sft.VISION_ENCODERS) if size == "navfom7b" else (TARGET_Q,)
    config.optimizer.lr_multipliers = ((r"^(q_head|v_head)/", 10.0),)
    episodes = {"tiny": 2, "small": 16, "navfom7b": 1200}[size]
    # Offline dataset per source (train split): expert, perturbed expert, and rollouts of the
    # SFT policy itself (the analogue of the paper's annotated real deployments).
    config.data.rft = ml_collections.ConfigDict({
        "tasks": ("socialnav",) if size == "tiny" else ("socialnav", "pointnav"),
        "expert": episodes,
        "noisy_expert": episodes,
        "policy_rollouts": episodes,
        "seed": 7,
        "render": True,
    })
    config.loss.videoqa_ratio = 0.0          # RFT trains on navigation transitions only
    config.eval.tasks = ("socialnav",)
    config.lock()
    return config
