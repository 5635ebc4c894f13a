"""Which simulator datasets an SFT config asks for: expert, perturbed-expert (DART) and drifting
episodes, with the configured nav-app route noise."""
import numpy as np
import pytest

from urbanvla_jax import geometry
from urbanvla_jax.data import collect, episodes, videoqa
from urbanvla_jax.sim import env as env_lib
from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import datasets, recipe, sft


def _requested_collections(monkeypatch, tmp_path, config) -> list:
    """The CollectConfigs `ensure_sft_datasets` asks the cache for (nothing is collected)."""
    requested = []

    def record(collection, cache_dir, **_):
        requested.append(collection)
        return str(tmp_path / collect.cache_key(collection))

    monkeypatch.setattr(collect, "cached", record)
    monkeypatch.setattr(episodes, "validate", lambda root: None)
    with config.unlocked():
        config.loss.videoqa_ratio = 0.0
    navigation, videoqa = datasets.ensure_sft_datasets(config, recipe.model_config(config))
    assert len(navigation) == len(requested) and videoqa == []
    return requested


def test_sft_data_is_expert_plus_noisy_expert_per_task(monkeypatch, tmp_path):
    requested = _requested_collections(monkeypatch, tmp_path, config_lib.load_config("sft.py:small"))
    got = sorted((c.policy, c.task, c.episodes, c.seed, c.route_noise) for c in requested)
    assert got == [("expert", "pointnav", 32, 0, "app"), ("expert", "socialnav", 32, 0, "app"),
                   ("noisy_expert", "pointnav", 16, 2, "app"), ("noisy_expert", "socialnav", 16, 2, "app")]


def test_drift_episodes_and_their_settings(monkeypatch, tmp_path):
    config = config_lib.load_config("sft.py:small")
    config.data.drift_episodes.pointnav = 4
    config.data.drift.prob = 0.2
    requested = _requested_collections(monkeypatch, tmp_path, config)
    drifting = [c for c in requested if c.policy == "drifting_expert"]
    assert [(c.task, c.episodes, c.seed, c.drift_prob, c.drift_steps, c.drift_max_m) for c in drifting] == [
        ("pointnav", 4, 3, 0.2, 6.0, 3.0)]
    # The other behaviour policies keep the collection defaults, hence their cache keys.
    default = collect.CollectConfig(out="-")
    assert all(c.drift_prob == default.drift_prob for c in requested if c.policy != "drifting_expert")


def test_route_noise_changes_the_collected_routes(tmp_path):
    # data.route_noise reaches the collected episodes: "sim" shows the reference route itself
    # (within the 5 cm Douglas-Peucker fit), "app" a route metres off it.
    config = config_lib.load_config("sft.py:tiny")
    model = recipe.model_config(config)
    gaps = {}
    for noise in ("sim", "app"):
        config.data.route_noise = noise
        collection = datasets.collect_config(config, model, "pointnav", 1, 0, render=False)
        task = env_lib.make_episode(collect.env_config(collection), collection.episode_seed(0))
        reference = np.asarray(task.reference_route, np.float64)
        moved = np.flatnonzero(np.any(np.diff(reference, axis=0) != 0, axis=1))
        reference = reference[: moved[-1] + 2]                 # drop the padding (end repeats)
        nav = np.asarray(task.nav_route)[: int(task.nav_route_len)]
        dense = geometry.resample(nav, 0.25)
        gaps[noise] = np.max(np.abs(geometry.project(reference, dense).lateral_m))
    assert gaps["sim"] < 0.06 and gaps["app"] > 1.0


def test_a_corrupt_videoqa_cache_is_an_error_before_training(monkeypatch, tmp_path):
    frames = np.zeros((2, 8, 8, 3), np.uint8)
    good = videoqa.VideoQAExample(frames, np.array([-0.5, 0.0], np.float32), "Is it?", "yes", "c", "a")
    root = str(tmp_path / "vqa")
    videoqa.write_videoqa(root, [good, good], source="sim")
    episodes.atomic_write_records(f"{root}/{videoqa.EXAMPLES}", iter([videoqa._encode(good), b"\x93bad"]))
    monkeypatch.setattr(videoqa, "cached_sim_videoqa", lambda *a, **k: root)
    config = config_lib.load_config("sft.py:tiny")
    with pytest.raises(episodes.DatasetError, match=r"\[1\]: bad example record"):
        datasets.cached_videoqa(config, recipe.model_config(config), 2)


def test_dagger_episodes_are_driven_by_the_learner_and_keyed_by_its_params(monkeypatch, tmp_path, save_run):
    """A DAgger dataset is collected with the trained policy, seed offset 4, in a folder that names
    the policy's checkpoint files: retraining the run in the same folder gives a new dataset."""
    config = config_lib.load_config("sft.py:tiny")
    run = tmp_path / "learner"
    task = sft.make_task(config, make_data=lambda: None)
    save_run(run, config, task, rng_seed=1)
    collected = []
    monkeypatch.setattr(collect, "collect", lambda c, **_: collected.append(c))
    monkeypatch.setattr(episodes, "validate", lambda root: None)
    with config.unlocked():
        config.data.cache_dir = str(tmp_path / "cache")
        config.data.dagger.policy = f"checkpoint:{run}"
        config.data.dagger.episodes.pointnav = 3
    model = recipe.model_config(config)
    first = datasets.cached_dagger(config, model, "pointnav", 3)
    (c,) = collected
    assert (c.policy, c.task, c.split, c.episodes, c.seed) == (f"checkpoint:{run}", "pointnav", "train", 3, 4)
    assert first.name.startswith(collect.cache_key(c)) and c.out == str(first)
    assert datasets.cached_dagger(config, model, "pointnav", 3) == first        # same params, same folder
    save_run(run, config, task, rng_seed=2, step=4)                               # the run trained on
    assert datasets.cached_dagger(config, model, "pointnav", 3) != first
    monkeypatch.setattr(collect, "cached", lambda c, cache_dir, **_: str(tmp_path / collect.cache_key(c)))
    with config.unlocked():
        config.loss.videoqa_ratio = 0.0
    navigation, _ = datasets.ensure_sft_datasets(config, model)
    assert len(navigation) == 5 and navigation[-1] == datasets.cached_dagger(config, model, "pointnav", 3)
    with config.unlocked():
        config.data.dagger.policy = "route_follower"
    with pytest.raises(ValueError, match="data.dagger.policy"):
        datasets.cached_dagger(config, model, "pointnav", 3)
