"""Which simulator datasets an SFT config asks for: expert and perturbed-expert (DART) episodes."""
from urbanvla_jax.data import collect, episodes
from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import datasets, sft


def test_sft_data_is_expert_plus_noisy_expert_per_task(monkeypatch, tmp_path):
    config = config_lib.load_config("sft.py:small")
    requested = []

    def record(collection, cache_dir, **_):
        requested.append(collection)
        return str(tmp_path / collect.cache_key(collection))

    monkeypatch.setattr(collect, "cached", record)
    monkeypatch.setattr(episodes, "validate", lambda root: None)          # nothing was collected
    with config.unlocked():
        config.loss.videoqa_ratio = 0.0
    navigation, videoqa = datasets.ensure_sft_datasets(config, sft.model_config(config))
    got = sorted((c.policy, c.task, c.episodes, c.seed, c.route_noise) for c in requested)
    assert got == [("expert", "pointnav", 32, 0, "app"), ("expert", "socialnav", 32, 0, "app"),
                   ("noisy_expert", "pointnav", 16, 2, "app"), ("noisy_expert", "socialnav", 16, 2, "app")]
    assert len(navigation) == 4 and videoqa == []
