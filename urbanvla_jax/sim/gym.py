"""The simulator behind Gymnasium: ``urbanvla_jax/PointNav-v0`` and ``urbanvla_jax/SocialNav-v0``.

    pip install -e '.[gym]'
    import gymnasium
    import urbanvla_jax.sim.gym            # registers the two environments
    env = gymnasium.make("urbanvla_jax/PointNav-v0", split="test", route_noise="app", image_size=64)
    envs = gymnasium.make_vec("urbanvla_jax/SocialNav-v0", num_envs=16)   # one batched simulator

Importing this module registers both ids (``gymnasium.make("urbanvla_jax.sim.gym:urbanvla_jax/
PointNav-v0")`` imports it for you). Keywords: ``task``, ``split``, ``route_noise``, ``image_size``
(pixels, an int or (height, width)) and ``gnss_noise_m`` replace those fields of ``config`` (an
``env.EnvConfig``, default ``EnvConfig()``), the way ``python -m urbanvla_jax.evaluate`` sets them;
``num_waypoints`` is N of the action; ``reward_weights`` weigh the reward's terms.

One decision (0.5 s) per step. The action is a timed trajectory (N, 3) float32, egocentric in the
frame of the current pose (x forward, y left metres, yaw radians), row i the pose i + 1 decisions
ahead (``env.step``; ``env.track_motion`` executes it). The observation is a dict: ``images``
(C, H, W, 3) uint8, the cameras in ``CameraConfig.names`` order (front, left, right, rear);
``gnss_pose`` (3,) float32, the GNSS fix (world x, y metres, yaw radians counter-clockwise from +x,
in [-pi, pi]); ``nav_route`` (R, 2) float32, the nav-app route in world metres, padded with its end
point; ``nav_route_len`` () int32, its valid points. The reward is
``completion * dRC - collision * contact - deviation * off-path`` (``env.step``'s reward terms,
weighed like the dataset's rewards). An episode terminates on arrival or on leaving the route
corridor, and is truncated at its time limit (``EnvParams.time_limit``).

Seeding: ``reset(seed=s)`` starts the episode that ``evaluate --seed s`` runs first (same world,
task, routes, pedestrians and GNSS noise), and every ``reset()`` after it the next seed, so k
resets replay ``evaluate --seed s --episodes k``; the first ``reset()`` without a seed draws one.
The vector env's ``reset(seed=s)`` starts seeds s .. s + n - 1 (``evaluate --seed s --batch n``),
``reset(seed=[s0, ..., s(n-1)])`` those; episodes started later take the next unused seeds in
order. ``info`` carries, every step, the episode's ``seed``, the true ``pose`` (3,), its
``route_completion``, the ``reward_terms``, the ``contacts`` (4,) bool (``env.CONTACT_KINDS``),
``invalid_action`` and ``min_pedestrian_distance_m``; at the step an episode ends, its ``outcome``
as ``rollout.Rollout.outcome`` scores it (seed, steps, route_completion, reached_goal,
out_of_corridor, success, driven_length_m, reference_length_m, nav_noise_m, contact_steps,
road_steps, invalid_actions).
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from types import MappingProxyType

import jax
import numpy as np

from urbanvla_jax.sim import env as env_lib
from urbanvla_jax.sim import rollout as rollout_lib

try:
    import gymnasium
    from gymnasium import spaces
    from gymnasium.vector import AutoresetMode, VectorEnv
    from gymnasium.vector.utils import batch_space
except ImportError as missing:
    raise ImportError(f"urbanvla_jax.sim.gym needs the 'gym' extra (gymnasium>=1.1; {missing}): "
                      "pip install -e '.[gym]'") from None

IDS = MappingProxyType({"urbanvla_jax/PointNav-v0": "pointnav", "urbanvla_jax/SocialNav-v0": "socialnav"})
# The dataset's reward (``data.episodes.DEFAULT_REWARD_WEIGHTS``): r = completion * dRC
# - collision * contact - deviation * off-path.
REWARD_WEIGHTS = MappingProxyType({"completion": 0.5, "collision": 1.0, "deviation": 1.0})
AUTORESET_MODES = (AutoresetMode.NEXT_STEP, AutoresetMode.DISABLED)
RENDER_MODES = ("rgb_array",)
SEED_LIMIT = 10_000_000       # the episode seeds of a split (``world.split_seed``)


def env_config(config: env_lib.EnvConfig | None = None, *, task: str | None = None, split: str | None = None,
               route_noise: str | None = None, image_size: int | Sequence[int] | None = None,
               gnss_noise_m: float | None = None) -> env_lib.EnvConfig:
    """``config`` (default ``EnvConfig()``) with the given fields replaced: ``image_size`` pixels,
    an int (square) or (height, width), sets the cameras' size; ``gnss_noise_m`` the GNSS position
    noise std, metres."""
    config = env_lib.EnvConfig() if config is None else config
    fields = {k: v for k, v in dict(task=task, split=split, route_noise=route_noise,
                                    gnss_noise_m=gnss_noise_m).items() if v is not None}
    if image_size is not None:
        height, width = (image_size, image_size) if isinstance(image_size, int) else tuple(image_size)
        fields["camera"] = dataclasses.replace(config.camera, height=int(height), width=int(width))
    return dataclasses.replace(config, **fields)


def observation_space(config: env_lib.EnvConfig) -> spaces.Dict:
    """One episode's observation space (see the module's docstring for units)."""
    cam, points = config.camera, config.nav_route_points
    return spaces.Dict({
        "images": spaces.Box(0, 255, (len(cam.azimuths), cam.height, cam.width, 3), np.uint8),
        "gnss_pose": spaces.Box(np.array([-np.inf, -np.inf, -math.pi], np.float32),
                                np.array([np.inf, np.inf, math.pi], np.float32), dtype=np.float32),
        "nav_route": spaces.Box(-np.inf, np.inf, (points, 2), np.float32),
        "nav_route_len": spaces.Box(1, points, (), np.int32),
    })


def action_space(config: env_lib.EnvConfig, num_waypoints: int) -> spaces.Box:
    """One episode's action space: a timed trajectory (N, 3) float32, egocentric (x forward, y left
    metres, yaw radians). Row i lies within (i + 1) * ``max_step_m`` of the robot on each axis (the
    most it drives per decision) and its yaw in [-pi, pi]. The env takes any finite trajectory (it
    drives towards row 0, at most ``max_step_m``); a non-finite one stops the robot for the decision
    (``info["invalid_action"]``)."""
    if num_waypoints < 1:
        raise ValueError(f"num_waypoints: expected >= 1, got {num_waypoints}")
    reach = config.max_step_m * np.arange(1, num_waypoints + 1, dtype=np.float32)
    high = np.stack([reach, reach, np.full(num_waypoints, math.pi, np.float32)], -1)
    return spaces.Box(-high, high, dtype=np.float32)


def check_reward_weights(weights: Mapping[str, float]) -> dict[str, float]:
    """``weights`` as a dict when its keys are those of ``REWARD_WEIGHTS``; else a ``ValueError``."""
    if set(weights) != set(REWARD_WEIGHTS):
        raise ValueError(f"reward_weights: expected the keys {sorted(REWARD_WEIGHTS)}, got {sorted(weights)}")
    return {k: float(v) for k, v in weights.items()}


def check_seed(seed) -> int:
    """An episode seed as an int in [0, SEED_LIMIT); else a ``ValueError``."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < SEED_LIMIT:
        raise ValueError(f"seed: expected an episode seed, an int in [0, {SEED_LIMIT}), got {seed!r}")
    return int(seed)


def _episode_keys(seeds: Sequence[int]) -> jax.Array:
    """The episodes' PRNG keys (GNSS noise), as ``rollout.Rollout`` derives them from the seeds."""
    return jax.vmap(jax.random.key)(np.asarray(seeds, np.uint32))


@jax.jit
def _put_slot(batch, one, slot):
    """``batch`` (a pytree with a leading episode axis) with episode ``slot`` replaced by the only
    episode of ``one``."""
    return jax.tree.map(lambda b, o: b.at[slot].set(o[0]), batch, one)


class EpisodeBatch:
    """Episodes in one batched simulator (``env.batch_step``, as ``rollout.Rollout`` steps them),
    each slot restartable on a seed of its own.

    ``params``, ``state`` and ``obs`` are the env's batched pytrees; ``seeds`` (B,) the slots'
    episode seeds; ``invalid_actions`` (B,) the malformed trajectories of each slot's episode.
    """

    def __init__(self, config: env_lib.EnvConfig, seeds: Sequence[int]):
        self.config = config
        self.seeds = np.array([check_seed(s) for s in seeds], np.int64)
        self.params = jax.device_put(env_lib.make_params(config, self.seeds.tolist()))
        self.state, self.obs = env_lib.batch_reset(self.params, _episode_keys(self.seeds))
        self.invalid_actions = np.zeros(len(self.seeds), np.int64)

    def restart(self, slot: int, seed: int) -> None:
        """Starts episode ``seed`` in ``slot``; the other slots go on as they were."""
        seed = check_seed(seed)
        params = jax.device_put(env_lib.make_params(self.config, [seed]))
        state, obs = env_lib.batch_reset(params, _episode_keys([seed]))
        self.params, self.state, self.obs = _put_slot((self.params, self.state, self.obs), (params, state, obs), slot)
        self.seeds[slot] = seed
        self.invalid_actions[slot] = 0

    def step(self, trajectories: np.ndarray) -> tuple[dict, np.ndarray, dict]:
        """Executes one decision of every slot: ``trajectories`` (B, N, 3) egocentric. Returns the
        reward terms, done (B,) and ``env.step``'s info, as numpy (finished episodes stay frozen)."""
        self.state, self.obs, rewards, done, info = env_lib.batch_step(self.params, self.state, trajectories)
        info = jax.tree.map(np.asarray, info)
        self.invalid_actions += info["invalid_action"]
        return jax.tree.map(np.asarray, rewards), np.asarray(done), info

    def observation(self) -> dict[str, np.ndarray]:
        """The batch's observation dict (fresh numpy copies; ``observation_space`` batched)."""
        o = self.obs
        return {"images": np.array(o.images), "gnss_pose": np.array(o.gnss_pose),
                "nav_route": np.array(o.nav_route), "nav_route_len": np.array(o.nav_route_len)}

    def route_completion(self) -> np.ndarray:
        """(B,) the completed fraction of each slot's reference route."""
        return np.asarray(self.state.progress_m / self.params.reference_length_m)

    def outcome(self, b: int) -> dict:
        """Slot ``b``'s episode so far, scored as ``rollout.Rollout.outcome`` scores it (its scalars)."""
        outcome = rollout_lib.scalar_outcome(self.state, self.params, b, int(self.seeds[b]))
        return {**outcome, "road_steps": outcome["contact_steps"]["road"],
                "invalid_actions": int(self.invalid_actions[b])}


def _reward(terms: dict, weights: dict[str, float]) -> np.ndarray:
    """(B,) float64 weighed reward of ``env.step``'s reward terms."""
    return (weights["completion"] * terms["completion"].astype(np.float64)
            - weights["collision"] * terms["collision"] - weights["deviation"] * terms["deviation"])


def _step_info(batch: EpisodeBatch, terms: dict, info: dict) -> dict[str, np.ndarray]:
    """The per-step info of every slot, batched (B, ...)."""
    return {"seed": batch.seeds.copy(), "pose": np.array(batch.obs.pose),
            "route_completion": batch.route_completion(),
            "reward_terms": {k: v.astype(np.float64) for k, v in terms.items()},
            "contacts": info["contacts"].copy(), "invalid_action": info["invalid_action"].copy(),
            "min_pedestrian_distance_m": info["min_pedestrian_distance_m"].astype(np.float64)}


def _for_every_slot(info: dict, num_envs: int) -> dict:
    """``info`` (values batched (B, ...)) with Gymnasium's vector masks: ``_key`` (B,) all True."""
    masked = {}
    for key, value in info.items():
        masked[key] = _for_every_slot(value, num_envs) if isinstance(value, dict) else value
        masked[f"_{key}"] = np.ones(num_envs, bool)
    return masked


def _endings(done: np.ndarray, info: dict) -> tuple[np.ndarray, np.ndarray]:
    """(terminated, truncated) (B,) bool: arrival or a corridor exit ends an episode, its time
    limit truncates it."""
    terminated = done & (info["reached_goal"] | info["out_of_corridor"])
    return terminated, done & ~terminated


def _camera_strip(images: np.ndarray) -> np.ndarray:
    """(C, H, W, 3) cameras -> one (H, C * W, 3) uint8 frame, side by side."""
    return np.concatenate(list(images), axis=1)


def _check_render_mode(render_mode: str | None) -> str | None:
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise ValueError(f"render_mode: expected None or one of {RENDER_MODES}, got {render_mode!r}")
    return render_mode


class NavigationEnv(gymnasium.Env):
    """One PointNav / SocialNav episode at a time (a batch of one; see the module's docstring).

    ``render()`` (``render_mode="rgb_array"``) gives the cameras side by side, (H, C * W, 3) uint8.
    """

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 2}

    def __init__(self, task: str | None = None, split: str | None = None, route_noise: str | None = None,
                 image_size: int | Sequence[int] | None = None, gnss_noise_m: float | None = None, *,
                 config: env_lib.EnvConfig | None = None, num_waypoints: int = 8,
                 reward_weights: Mapping[str, float] = REWARD_WEIGHTS, render_mode: str | None = None):
        self.config = env_config(config, task=task, split=split, route_noise=route_noise,
                                 image_size=image_size, gnss_noise_m=gnss_noise_m)
        self.num_waypoints = num_waypoints
        self.reward_weights = check_reward_weights(reward_weights)
        self.render_mode = _check_render_mode(render_mode)
        self.observation_space = observation_space(self.config)
        self.action_space = action_space(self.config, num_waypoints)
        self.batch: EpisodeBatch | None = None
        self._next_seed: int | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Starts episode ``seed`` (default: the one after the last, or a drawn one the first time)."""
        if seed is not None:
            seed = check_seed(seed)
        super().reset(seed=seed)
        if seed is None:
            seed = self._next_seed if self._next_seed is not None else int(self.np_random.integers(SEED_LIMIT))
        self.batch = EpisodeBatch(self.config, [seed])
        self._next_seed = (seed + 1) % SEED_LIMIT
        return self._observation(), {"seed": seed}

    def step(self, action):
        if self.batch is None:
            raise RuntimeError("step: the env has no episode yet; call reset() first")
        trajectory = np.asarray(action, np.float32)
        if trajectory.shape != self.action_space.shape:
            raise ValueError(f"action: expected a trajectory of shape {self.action_space.shape}, "
                             f"got {trajectory.shape}")
        terms, done, info = self.batch.step(trajectory[None])
        terminated, truncated = _endings(done, info)
        step_info = jax.tree.map(lambda a: a[0].item() if a[0].ndim == 0 else a[0],
                                 _step_info(self.batch, terms, info))
        if done[0] and info["live"][0]:
            step_info["outcome"] = self.batch.outcome(0)
        return (self._observation(), float(_reward(terms, self.reward_weights)[0]), bool(terminated[0]),
                bool(truncated[0]), step_info)

    def render(self):
        if self.render_mode is None or self.batch is None:
            return None
        return _camera_strip(np.asarray(self.batch.obs.images[0]))

    def _observation(self) -> dict[str, np.ndarray]:
        return {k: v[0, ...] for k, v in self.batch.observation().items()}


class NavigationVectorEnv(VectorEnv):
    """``num_envs`` PointNav / SocialNav episodes in one batched JAX simulator (one ``env.batch_step``
    per step for all of them; see the module's docstring).

    ``autoreset_mode``: ``NEXT_STEP`` (Gymnasium's default): the step after an episode ends starts
    the next unused seed in its slot, returning its first observation with zero reward and neither
    flag set (that slot's action is ignored). ``DISABLED``: an ended episode stays frozen (zero
    reward, its terminated / truncated flag repeated) until ``reset(options={"reset_mask": mask})``
    restarts the slots of ``mask`` (B,) bool, the way ``evaluate`` runs a batch to its end.
    ``render()`` gives each slot's cameras side by side.
    """

    def __init__(self, num_envs: int, task: str | None = None, split: str | None = None,
                 route_noise: str | None = None, image_size: int | Sequence[int] | None = None,
                 gnss_noise_m: float | None = None, *, config: env_lib.EnvConfig | None = None,
                 num_waypoints: int = 8, reward_weights: Mapping[str, float] = REWARD_WEIGHTS,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP, render_mode: str | None = None):
        if num_envs < 1:
            raise ValueError(f"num_envs: expected >= 1, got {num_envs}")
        mode = AutoresetMode(autoreset_mode)
        if mode not in AUTORESET_MODES:
            raise ValueError(f"autoreset_mode: expected one of {[m.value for m in AUTORESET_MODES]}, "
                             f"got {mode.value!r}")
        self.config = env_config(config, task=task, split=split, route_noise=route_noise,
                                 image_size=image_size, gnss_noise_m=gnss_noise_m)
        self.num_envs, self.num_waypoints, self.autoreset_mode = num_envs, num_waypoints, mode
        self.reward_weights = check_reward_weights(reward_weights)
        self.render_mode = _check_render_mode(render_mode)
        self.metadata = {"render_modes": list(RENDER_MODES), "render_fps": 2, "autoreset_mode": mode}
        self.single_observation_space = observation_space(self.config)
        self.single_action_space = action_space(self.config, num_waypoints)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.batch: EpisodeBatch | None = None
        self._next_seed: int | None = None
        self._autoreset = np.zeros(num_envs, bool)

    def reset(self, *, seed: int | Sequence[int] | None = None, options: dict | None = None):
        """Starts episodes: ``seed`` s -> seeds s .. s + n - 1, a list -> those, None -> the next
        unused ones (drawn the first time). ``options["reset_mask"]`` (B,) bool restarts only those
        slots (with their entries of the seeds)."""
        seeds = self._reset_seeds(seed)
        mask = np.ones(self.num_envs, bool) if options is None or "reset_mask" not in options \
            else self._check_reset_mask(options["reset_mask"])
        if seeds is None:
            start = self._next_seed if self._next_seed is not None else int(self.np_random.integers(SEED_LIMIT))
            seeds = np.zeros(self.num_envs, np.int64)
            seeds[mask] = (start + np.arange(mask.sum())) % SEED_LIMIT
        if self.batch is None or mask.all():
            self.batch = EpisodeBatch(self.config, seeds.tolist())
        else:
            for b in np.flatnonzero(mask):
                self.batch.restart(int(b), int(seeds[b]))
        self._next_seed = (int(seeds[mask].max()) + 1) % SEED_LIMIT
        self._autoreset[mask] = False
        return self.batch.observation(), {"seed": self.batch.seeds.copy(), "_seed": mask}

    def step(self, actions):
        if self.batch is None:
            raise RuntimeError("step: the env has no episodes yet; call reset() first")
        trajectories = np.asarray(actions, np.float32)
        if trajectories.shape != self.action_space.shape:
            raise ValueError(f"actions: expected trajectories of shape {self.action_space.shape}, "
                             f"got {trajectories.shape}")
        terms, done, info = self.batch.step(trajectories)
        terminated, truncated = _endings(done, info)
        rewards = _reward(terms, self.reward_weights)
        ending = done & info["live"]
        infos = {}
        for b in np.flatnonzero(ending):
            infos = self._add_info(infos, {"outcome": self.batch.outcome(int(b))}, int(b))
        for b in np.flatnonzero(self._autoreset):
            self.batch.restart(int(b), self._next_seed)
            self._next_seed = (self._next_seed + 1) % SEED_LIMIT
        terminated[self._autoreset] = truncated[self._autoreset] = False
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            self._autoreset = ending.copy()
        infos.update(_for_every_slot(_step_info(self.batch, terms, info), self.num_envs))
        return self.batch.observation(), rewards, terminated, truncated, infos

    def render(self):
        if self.render_mode is None or self.batch is None:
            return None
        return tuple(_camera_strip(images) for images in np.asarray(self.batch.obs.images))

    def _reset_seeds(self, seed) -> np.ndarray | None:
        if seed is None:
            return None
        if isinstance(seed, (int, np.integer)):
            first = check_seed(seed)
            super().reset(seed=first)
            return np.array([check_seed(first + i) for i in range(self.num_envs)], np.int64)
        seeds = [check_seed(s) for s in seed]
        if len(seeds) != self.num_envs:
            raise ValueError(f"seed: expected {self.num_envs} episode seeds (num_envs), got {len(seeds)}")
        super().reset(seed=seeds[0])
        return np.array(seeds, np.int64)

    def _check_reset_mask(self, mask) -> np.ndarray:
        mask = np.asarray(mask)
        if mask.shape != (self.num_envs,) or mask.dtype != np.bool_ or not mask.any():
            raise ValueError(f"options['reset_mask']: expected a ({self.num_envs},) bool array with at least "
                             f"one True, got {mask.dtype} {mask.shape}")
        if self.batch is None and not mask.all():
            raise ValueError("options['reset_mask']: the first reset starts every slot; expected all True")
        return mask


def register() -> None:
    """Registers ``IDS`` with Gymnasium (importing this module does), the vector env as their
    ``vector_entry_point``."""
    for env_id, task in IDS.items():
        gymnasium.register(id=env_id, entry_point="urbanvla_jax.sim.gym:NavigationEnv",
                           vector_entry_point="urbanvla_jax.sim.gym:NavigationVectorEnv", kwargs={"task": task})


register()
