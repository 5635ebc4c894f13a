"""Config files and overrides: resolution, parsing by field type, errors naming the valid keys."""
import pytest

from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import sft


def test_bare_name_resolves_in_configs_dir_and_arg_picks_size():
    config = config_lib.load_config("sft.py:tiny")
    assert config.model.preset == "tiny"
    assert config.name == "sft_tiny"
    assert config_lib.load_config("configs/sft.py").model.preset == "small"


def test_configs_resolve_from_any_directory_through_the_package(tmp_path, monkeypatch):
    """Outside the repository (as after a wheel install) the package's configs serve."""
    monkeypatch.chdir(tmp_path)
    package_configs = config_lib.CONFIG_DIRS[-1]
    assert config_lib.resolve_config_path("configs/rft.py") == package_configs / "rft.py"
    assert config_lib.resolve_config_path("sft.py").samefile(package_configs / "sft.py")
    assert config_lib.load_config("configs/rft.py:tiny").task == "rft"


def test_unknown_size_lists_valid_ones():
    with pytest.raises(ValueError, match=r"valid sizes are \['tiny', 'small', 'navfom7b'\]"):
        config_lib.load_config("sft.py:huge")


def test_missing_config_file_is_a_clear_error():
    with pytest.raises(ValueError, match="no config file 'nope.py'"):
        config_lib.load_config("nope.py")


def test_malformed_config_file(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("def get_config(arg:\n")
    with pytest.raises(ValueError, match="not valid Python"):
        config_lib.load_config(str(bad))
    no_fn = tmp_path / "nofn.py"
    no_fn.write_text("X = 1\n")
    with pytest.raises(ValueError, match="defines no get_config"):
        config_lib.load_config(str(no_fn))


def test_overrides_parse_by_field_type():
    config = config_lib.load_config("sft.py:tiny")
    overrides, rest = config_lib.split_override_args(
        ["--config.steps=7", "--workdir", "/x", "--config.optimizer.learning_rate", "0.5",
         "--config.data.shuffle=false", "--config.optimizer.freeze=('^llm/.*',)",
         "--config.model.preset=small"]
    )
    assert rest == ["--workdir", "/x"]
    config_lib.apply_overrides(config, overrides)
    assert config.steps == 7 and isinstance(config.steps, int)
    assert config.optimizer.learning_rate == 0.5
    assert config.data.shuffle is False
    assert config.optimizer.freeze == ("^llm/.*",)
    assert config.model.preset == "small"


def test_override_errors_name_key_and_type():
    config = config_lib.load_config("sft.py:tiny")
    with pytest.raises(ValueError, match=r"--config.steps: expected a value of type int, got '1.5'"):
        config_lib.apply_overrides(config, [("steps", "1.5")])
    with pytest.raises(ValueError, match=r"--config.data.shuffle: expected a value of type bool"):
        config_lib.apply_overrides(config, [("data.shuffle", "maybe")])
    with pytest.raises(ValueError, match=r"unknown config key; valid keys are \[.*'optimizer.learning_rate'"):
        config_lib.apply_overrides(config, [("optimizer.lr", "1")])
    with pytest.raises(ValueError, match="unknown config key"):
        config_lib.apply_overrides(config, [("optimizer", "1")])


def test_config_is_locked_and_json_round_trips():
    config = config_lib.load_config("sft.py:tiny")
    with pytest.raises(AttributeError):
        config.not_a_field = 1
    back = config_lib.from_json(config_lib.to_json(config))
    assert back.eval.splits == ("test",) and back.optimizer.freeze == config.optimizer.freeze
    assert back.to_dict() == config.to_dict()


def test_unknown_evaluation_ablation_fails_before_training():
    config = config_lib.load_config("sft.py:tiny")
    config.eval.ablations = ("cameras", "lidar")
    with pytest.raises(ValueError, match=r"eval.ablations: expected names from .*got \['lidar'\]"):
        sft.make_evaluation(config)
    config.eval.ablations = ("cameras", "history", "route")
    assert callable(sft.make_evaluation(config))
