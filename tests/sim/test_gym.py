"""The simulator behind Gymnasium: the checker, the ids' keywords, seeding, and a vector run
scored as ``evaluate`` scores the same seeds."""
import sys
import types

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402
from gymnasium.vector import AutoresetMode  # noqa: E402

from urbanvla_jax.data import episodes as E  # noqa: E402
from urbanvla_jax.evaluation import closed_loop  # noqa: E402
from urbanvla_jax.sim import env as env_lib  # noqa: E402
from urbanvla_jax.sim import gym as gym_lib  # noqa: E402
from urbanvla_jax.sim import render as render_lib  # noqa: E402
from urbanvla_jax.sim import world as world_lib  # noqa: E402
from urbanvla_jax.sim.route_follower import RouteFollower  # noqa: E402

IMAGE_SIZE = 16
# The route follower is blind: evaluate and the vector env skip the cameras (as evaluate's expert
# reference run does), so that the batch's programs compile once.
CONFIG = env_lib.EnvConfig(camera=render_lib.CameraConfig(height=IMAGE_SIZE, width=IMAGE_SIZE), render=False)
SEED, EPISODES = 3, 3
FOLLOWER = RouteFollower()
SCORED = ("seed", "steps", "reached_goal", "out_of_corridor", "driven_length_m", "reference_length_m",
          "road_steps", "invalid_actions")


@pytest.fixture(scope="module")
def evaluated():
    """``evaluate``'s per-episode results of the route follower on seeds SEED .. SEED + EPISODES - 1."""
    result = closed_loop.evaluate(CONFIG, "route_follower", EPISODES, seed=SEED, batch=EPISODES,
                                  show_progress=False)
    return result["per_episode"]


def _drive(observation) -> np.ndarray:
    """The route follower's trajectories (B, N, 3) for a batched observation dict."""
    return np.asarray(FOLLOWER(types.SimpleNamespace(**observation)))


def _slot(info: dict, b: int) -> dict:
    """Slot ``b``'s entries of a vector env's info (its ``_key`` masks left out)."""
    return {k: _slot(v, b) if isinstance(v, dict) else v[b] for k, v in info.items() if not k.startswith("_")}


def _assert_scored_alike(outcome: dict, expected: dict) -> None:
    for key in SCORED:
        assert outcome[key] == expected[key], key
    assert float(outcome["success"]) == expected["success"]
    assert outcome["route_completion"] == pytest.approx(expected["rc"], abs=1e-6)
    contacts = outcome["contact_steps"]
    assert contacts["object"] + contacts["pedestrian"] + contacts["building"] == expected["cost"]


def test_check_env_passes_on_a_registered_id():
    env = gymnasium.make("urbanvla_jax/PointNav-v0", image_size=IMAGE_SIZE, render_mode="rgb_array")
    check_env(env.unwrapped)
    env.reset(seed=SEED)
    frame = env.render()
    assert frame.shape == (IMAGE_SIZE, 4 * IMAGE_SIZE, 3) and frame.dtype == np.uint8


def test_the_ids_keywords_set_the_config_and_the_spaces_say_the_shapes():
    env = gymnasium.make("urbanvla_jax/SocialNav-v0", split="unseen", route_noise="app",
                         image_size=(IMAGE_SIZE, 24), gnss_noise_m=0.5).unwrapped
    assert env.config == env_lib.EnvConfig(task="socialnav", split="unseen", route_noise="app", gnss_noise_m=0.5,
                                           camera=render_lib.CameraConfig(height=IMAGE_SIZE, width=24))
    space = env.observation_space
    assert space["images"].shape == (4, IMAGE_SIZE, 24, 3) and space["images"].dtype == np.uint8
    assert space["nav_route"].shape == (env.config.nav_route_points, 2) and space["nav_route_len"].shape == ()
    assert env.action_space.shape == (8, 3) and env.action_space.dtype == np.float32
    assert env.action_space.high[0, 0] == env.config.max_step_m
    assert env.action_space.high[7, 1] == 8 * env.config.max_step_m
    with pytest.raises(ValueError, match="route_noise"):
        gymnasium.make("urbanvla_jax/PointNav-v0", route_noise="gps")


def test_the_reward_weighs_its_terms_as_the_dataset_does():
    assert dict(gym_lib.REWARD_WEIGHTS) == E.DEFAULT_REWARD_WEIGHTS
    with pytest.raises(ValueError, match="reward_weights"):
        gym_lib.NavigationEnv(reward_weights={"completion": 1.0})


def test_episode_seeds_are_those_a_split_holds():
    world_lib.split_seed(gym_lib.SEED_LIMIT - 1, "test")
    with pytest.raises(ValueError, match="seed"):
        world_lib.split_seed(gym_lib.SEED_LIMIT, "test")
    with pytest.raises(ValueError, match="episode seed"):
        gym_lib.NavigationEnv(config=CONFIG).reset(seed=-1)


def test_reset_seeds_replay_evaluates_episodes(evaluated):
    env = gymnasium.make("urbanvla_jax/PointNav-v0", image_size=IMAGE_SIZE)  # its cameras do not change an episode
    for b, expected in enumerate(evaluated):
        observation, info = env.reset(seed=SEED) if b == 0 else env.reset()
        assert info["seed"] == SEED + b
        done = False
        while not done:
            trajectory = _drive({k: v[None] for k, v in observation.items()})[0]
            observation, reward, terminated, truncated, info = env.step(trajectory)
            done = terminated or truncated
        _assert_scored_alike(info["outcome"], expected)
        assert terminated == (info["outcome"]["reached_goal"] or info["outcome"]["out_of_corridor"])


def test_a_vector_run_scores_as_evaluate_for_the_same_seeds(evaluated):
    envs = gymnasium.make_vec("urbanvla_jax/PointNav-v0", num_envs=EPISODES, config=CONFIG)
    assert envs.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    observation, info = envs.reset(seed=SEED)
    assert info["seed"].tolist() == list(range(SEED, SEED + EPISODES))
    outcomes, restarted, ended = {}, [], np.zeros(EPISODES, bool)
    while len(outcomes) < EPISODES:
        observation, rewards, terminated, truncated, info = envs.step(_drive(observation))
        assert observation in envs.observation_space
        for b in np.flatnonzero(ended):                # next-step autoreset: a new episode, no reward
            restarted.append(int(info["seed"][b]))
            assert rewards[b] == 0.0 and not terminated[b] and not truncated[b]
        for b in np.flatnonzero(info.get("_outcome", [])):
            outcome = _slot(info["outcome"], b)
            assert terminated[b] or truncated[b]
            outcomes.setdefault(int(outcome["seed"]), outcome)
        ended = terminated | truncated
    for expected in evaluated:
        _assert_scored_alike(outcomes[expected["seed"]], expected)
    assert restarted and sorted(restarted) == list(range(SEED + EPISODES, SEED + EPISODES + len(restarted)))


def test_without_autoreset_a_finished_episode_waits_for_its_reset_mask():
    envs = gym_lib.NavigationVectorEnv(EPISODES, config=CONFIG, autoreset_mode="Disabled")
    envs.reset(seed=SEED)
    backing = np.zeros(envs.action_space.shape, np.float32)
    backing[:, 0, 0] = -1.5                            # back up 1.5 m a decision, off the route's start
    backing[0, 0, 0] = np.nan                          # slot 0: a malformed trajectory (the robot stops)
    _, _, terminated, _, info = envs.step(backing)
    assert info["invalid_action"].tolist() == [True, False, False]
    for _ in range(10):
        if terminated[1]:
            break
        _, _, terminated, _, info = envs.step(backing)
    assert terminated[1] and info["_outcome"][1] and info["outcome"]["out_of_corridor"][1]
    pose = info["pose"][1]
    _, rewards, terminated, _, info = envs.step(backing)
    assert terminated[1] and rewards[1] == 0.0 and not info.get("_outcome", np.zeros(EPISODES, bool))[1]
    np.testing.assert_array_equal(info["pose"][1], pose)          # frozen
    mask = np.array([False, True, False])
    observation, info = envs.reset(seed=[0, SEED + 5, 0], options={"reset_mask": mask})
    assert info["seed"].tolist() == [SEED, SEED + 5, SEED + 2] and info["_seed"].tolist() == mask.tolist()
    alone, _ = gym_lib.NavigationEnv(config=CONFIG).reset(seed=SEED + 5)
    for key, value in alone.items():
        np.testing.assert_array_equal(observation[key][1], value)
    _, _, terminated, _, _ = envs.step(np.zeros(envs.action_space.shape, np.float32))
    assert not terminated[1]
    with pytest.raises(ValueError, match="reset_mask"):
        envs.reset(options={"reset_mask": np.zeros(EPISODES, bool)})
    with pytest.raises(ValueError, match="actions"):
        envs.step(np.zeros((EPISODES, 5, 3), np.float32))


def test_without_the_extra_the_import_names_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "gymnasium", None)
    monkeypatch.delitem(sys.modules, "urbanvla_jax.sim.gym")
    with pytest.raises(ImportError, match=r"needs the 'gym' extra .*pip install -e '\.\[gym\]'"):
        __import__("urbanvla_jax.sim.gym")
