"""Supervised fine-tuning (paper §III-C, "SFT"): trajectory MSE + VideoQA cross-entropy.

``get_config(arg)`` with ``arg`` in ``tiny`` (tests, CI: under a minute), ``small`` (default:
one CPU machine, about 30 minutes end to end) or ``navfom7b`` (pods: Qwen2-7B + DINOv2-L +
SigLIP-so400m, vision encoders frozen as in the base model's recipe).

    python -m urbanvla_jax.train --config configs/sft.py[:tiny|small|navfom7b] \
        [--workdir DIR] [--config.optimizer.learning_rate=3e-4 ...]
"""
import ml_collections

SIZES = ("tiny", "small", "navfom7b")
DEFAULT_SIZE = "small"

# Regexes on '/'-joined parameter paths (e.g. "visual/encoder/dinov2/encoder/layers/mlp/fc1/kernel").
VISION_ENCODERS = r"^visual/encoder/"
VALUE_HEADS = r"^(q_head|v_head)/"          # trained by RFT (IQL), not by SFT
NEW_MODULES = r"^(action_query|action_head|visual/projector|visual/indicator)(/|$)"


def _optimizer(size: str) -> ml_collections.ConfigDict:
    lr, warmup, clip = {"tiny": (3e-3, 2, 1.0), "small": (1e-3, 60, 1.0), "navfom7b": (2e-5, 500, 1.0)}[size]
    return ml_collections.ConfigDict(
        {
            "learning_rate": lr,              # peak, after linear warmup; cosine decay to `end_lr_ratio`
            "warmup_steps": warmup,
            "end_lr_ratio": 0.1,
            "weight_decay": 0.01 if size != "navfom7b" else 0.0,  # on kernels and embeddings only
            "b1": 0.9,
            "b2": 0.95,
            "eps": 1e-8,
            "clip_norm": clip,                # global-norm clipping over the trainable params
            # (regex, multiplier) pairs on param paths; first match wins, others use 1.0.
            # Modules new on top of the pretrained NavFoM backbone learn faster there. With
            # init.vision, ((VISION_ENCODERS, 0.1),) fine-tunes the perception stage's encoders at
            # a tenth of the rate (BENCHMARKS "Perception pretraining").
            "lr_multipliers": ((NEW_MODULES, 10.0),) if size == "navfom7b" else (),
            # Params whose path matches one of these get no update and no optimizer state
            # (vision encoders frozen for navfom7b, as in the base model's recipe).
            "freeze": (VALUE_HEADS, VISION_ENCODERS) if size == "navfom7b" else (VALUE_HEADS,),
        }
    )


def _data(size: str) -> ml_collections.ConfigDict:
    episodes, noisy, max_steps = {"tiny": (2, 1, 12), "small": (32, 16, 0), "navfom7b": (2000, 1000, 0)}[size]
    return ml_collections.ConfigDict(
        {
            # Simulator datasets are collected once into the cache and reused by later runs.
            "cache_dir": "~/.cache/urbanvla_jax/datasets",
            "episodes": {"pointnav": episodes, "socialnav": episodes},   # train split, expert
            # Episodes driven by the perturbed expert, labelled with the expert's plan (DART,
            # Laskey et al. 2017): the recoveries from off-route states that the policy's own
            # errors lead to, which expert-only demonstrations never show.
            "noisy_episodes": {"pointnav": noisy, "socialnav": noisy},
            # Episodes where the blind route follower drives for random stretches, drifting along
            # the nav-app route's offset, labelled with the expert's way back (DAgger-style
            # aggregation): the roadbook says "on route", only the cameras say otherwise.
            "drift_episodes": {"pointnav": 0, "socialnav": 0},
            # data.collect.CollectConfig drift_prob / drift_steps / drift_max_m: chance per expert
            # decision that a drift starts, its mean length (decisions), the distance from the
            # reference route (metres, inside the 5 m corridor) that ends it.
            "drift": {"prob": 0.05, "steps": 6.0, "max_m": 3.0},
            # DAgger (Ross et al. 2011): episodes driven by a trained policy ("checkpoint:RUN" or
            # "bundle:DIR"; "" = none), every step labelled with the expert's plan: the states the
            # learner's own errors lead to. One round: train, then retrain with the first run here
            # (one round from the frozen-encoder, shifted-roadbook run did worse: BENCHMARKS).
            "dagger": {"policy": "", "episodes": {"pointnav": 0, "socialnav": 0}},
            "videoqa_episodes": max(1, episodes // 4),   # sim episodes turned into VideoQA
            "collect_seed": 0,
            # Nav-app route of the collected episodes: "app" (coarse, offset, noisy) or "sim"
            # (the accurate route; the paper's "without HTL" ablation trains on these).
            "route_noise": "app",
            "max_steps": max_steps,             # decisions per collected episode (0: the env's horizon)
            # Pipeline (data.pipeline.PipelineConfig); frames, cameras, image size and
            # trajectory scales come from the model preset.
            "frame_stride": 1,                  # policy steps (0.5 s at 2 Hz) between frames
            # The instruction (route.roadbook.INSTRUCTIONS): "roadbook", the paper's text of the 20
            # waypoints and the next-turn cue (~120, up to ~210 tokens with the bundled tokenizer;
            # Qwen2's splits numbers into digits: up to ~240 with the chat format's suffix), or
            # "turn_cue", the cue alone (up to 14 tokens with the bundled tokenizer: set
            # max_tokens=16), the waypoints then read only by the numeric roadbook token. The
            # cue alone trains 1.44x the samples a second but drove worse on development episodes
            # (BENCHMARKS "The instruction as a config choice"), so the paper's text stays.
            "instruction": "roadbook",
            "max_tokens": 256 if size == "navfom7b" else 160,
            "videoqa_max_tokens": 48,
            "htl_probability": 0.5,             # HTL-lifted route vs the nav-app route
            # Random world-frame translation (metres, uniform in a disc) of each sample's
            # roadbook route: an augmentation against reading the sidewalk off the route. With
            # the perception stage's encoders frozen, 6.0 makes the policy use its cameras, but it
            # drove worse on unseen sidewalks (BENCHMARKS "taking the roadbook shortcut away").
            "roadbook_shift_m": 0.0,
            "shuffle": True,
            "read_threads": 2,
            "prefetch_buffer": 8,
        }
    )


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    """SFT config for model size ``arg`` (default ``small``); locked: unknown keys are errors."""
    size = arg or DEFAULT_SIZE
    if size not in SIZES:
        raise ValueError(f"configs/sft.py: unknown size {size!r}; valid sizes are {list(SIZES)}")
    steps, batch = {"tiny": (6, 4), "small": (600, 16), "navfom7b": (20000, 256)}[size]
    config = ml_collections.ConfigDict(
        {
            "name": "sft" if size == DEFAULT_SIZE else f"sft_{size}",
            "task": "sft",
            "seed": 0,
            "model": {
                "preset": size,
                # Compute dtype; params stay float32. Empty = the preset's own.
                "dtype": "",
                # Depths (0 = the preset's): decoder layers and layers of each ViT, widths kept;
                # a reduced-depth navfom7b is how bench/train_step.py times its layers on one chip.
                "llm_layers": 0,
                "vision_layers": 0,
                # (x m, y m, yaw rad) divisors of the last waypoint of the trajectory targets
                # (waypoint i's are i / N of them: models.heads.waypoint_scales); () = the
                # preset's. For the simulator's 4 s labels: x and yaw their 99th percentiles
                # (12 m, 1.9 rad), y 4 m (its spread at 4 s, under its 99th percentile of 10 m, made
                # by corners), so that the executed first waypoint's lateral part still weighs.
                "trajectory_scale": () if size == "navfom7b" else (12.0, 4.0, 1.9),
                # R of the numeric roadbook token (models.roadbook_token); 0 = the roadbook as
                # text only, as in the paper; -1 = the preset's (20 tiny/small, 0 navfom7b).
                "roadbook_waypoints": -1,
                # text.chat format of instructions and VideoQA prompts: "none", "chatml"; "" = the
                # LLM's (ChatML for a Qwen2 tokenizer, with init.llm), else none.
                "chat_format": "",
                # The oracle-perception diagnostic: the simulator's privileged scene (sim.scene:
                # where the walkway is, the nearest objects and pedestrians) as one extra input
                # token, the cameras grey. It measures the ceiling of labels + controller +
                # imitation; its policies drive only in the simulator.
                "oracle_perception": False,
            },
            # Pretrained weights of a new run (train.pretrained); "" = fresh. llm / dinov2 / siglip:
            # a downloaded Hugging Face directory or its third_party_weights/convert.py output;
            # urbanvla: another run's directory (all of its params). The tokenizer follows init.llm.
            # vision: the encoders of a perception run (train.perception): its directory, or a
            # config such as "perception.py:small", whose run is trained first (or reused from
            # the cache beside data.cache_dir) and then initialises both ViT towers. Not the
            # default: SFT from them has a lower open-loop error but did worse in closed loop
            # (BENCHMARKS "Perception pretraining").
            "init": {"llm": "", "vision": "", "dinov2": "", "siglip": "", "urbanvla": ""},
            # Mesh axis sizes; one may be -1 (filled with the remaining devices).
            "mesh": {"data": -1, "fsdp": 1, "tensor": 1}
            if size != "navfom7b"
            else {"data": 1, "fsdp": -1, "tensor": 1},
            "optimizer": _optimizer(size),
            "loss": {
                "beta": 10.0,              # weight of the trajectory MSE (NavFoM's beta)
                "videoqa_ratio": 0.25,     # fraction of each batch that is VideoQA samples
                # Weight of the auxiliary walkway head (TransFuser-style, models.heads.WalkwayHead):
                # the visual tokens predict where the walkway is (sim.walkway's fields, stored per
                # collected step), so the encoders learn to see it during SFT; 0 = no head.
                "walkway_aux": 0.0,
            },
            "data": _data(size),
            "steps": steps,
            "batch_size": batch,           # global: navigation + VideoQA samples per step
            "log_every": 1 if size == "tiny" else 10,
            "checkpoint_every": 3 if size == "tiny" else 100,
            "keep_checkpoints": 3,
            # Steps in a row whose update is dropped (non-finite loss, gradients or update) that
            # stop the run with an error (train.loop.SkipWatch).
            "max_consecutive_skipped": 20,
            "eval": {
                # Closed-loop evaluation after training: every (task, split, route noise).
                "at_end": True,
                "episodes": 1 if size == "tiny" else 10,
                "tasks": ("pointnav",) if size == "tiny" else ("pointnav", "socialnav"),
                "splits": ("test",) if size == "tiny" else ("test", "unseen"),
                "route_noise": ("app",) if size == "tiny" else ("sim", "app"),
                # The privileged expert is left out (SR 1.0 everywhere; `evaluate --policy expert`).
                "baselines": () if size == "tiny" else ("route_follower",),
                # The trained policy again with one input taken away (evaluate.ABLATIONS), on
                # the nav-app route cells: how much its cameras carry.
                "ablations": () if size == "tiny" else ("cameras",),
                # Episode seeds seed .. seed + episodes - 1 of the test splits; 10,000 and up are
                # used by no collection, tuning or model selection.
                "seed": 10_000,
                "batch": 16,
                # The open-loop check during training (train.open_loop), logged and plotted in
                # curves.png: the last waypoint's lateral error of the policy, the policy on grey
                # frames and pure pursuit of the roadbook, on `max_samples` frames (evenly spaced) of
                # `episodes` nav-app-route episodes per (task, behaviour) of the test split,
                # development seeds (collection seed 0), every `every` steps (0: off).
                "open_loop": {
                    "every": 0 if size == "tiny" else 100,
                    "episodes": 1 if size == "tiny" else 6,
                    "tasks": ("pointnav",) if size == "tiny" else ("pointnav", "socialnav"),
                    "behaviours": ("expert", "noisy_expert", "drifting_expert"),
                    "max_samples": 8 if size == "tiny" else 96,
                },
            },
        }
    )
    config.lock()
    return config
