"""The open-loop check (train.open_loop) on hand-built cases whose errors are known, and logged by a
tiny SFT run."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from urbanvla_jax.models import heads
from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import loop, open_loop, sft

SCALE = (1.5, 0.4, 0.85)


def _straight(length_m: float, lateral_m: float, n: int = 8) -> np.ndarray:
    """(N, 3) waypoints evenly along x to `length_m`, the last one `lateral_m` to the left."""
    t = np.zeros((n, 3), np.float32)
    t[:, 0] = np.linspace(length_m / n, length_m, n)
    t[:, 1] = np.linspace(lateral_m / n, lateral_m, n)
    return t


def test_errors_by_hand():
    target = _straight(1.0, 0.2)
    prediction = target.copy()
    prediction[:, 0] += 0.3                       # 0.3 m further at every waypoint
    prediction[-1, 1] -= 0.4                      # and the last one 0.4 m to the right
    norm = lambda t: np.asarray(heads.normalize(jnp.asarray(t[None]), SCALE))  # noqa: E731
    out = {k: float(v[0]) for k, v in open_loop.errors(norm(prediction), norm(target), SCALE).items()}
    assert out["lateral_m"] == pytest.approx(0.4, abs=1e-6)
    assert out["fde_m"] == pytest.approx(0.5, abs=1e-6)                  # the 0.3-0.4-0.5 triangle
    assert out["ade_m"] == pytest.approx((7 * 0.3 + 0.5) / 8, abs=1e-6)
    assert out["first_lateral_m"] == pytest.approx(0.0, abs=1e-6)
    # Waypoint i's scale is i / 8 of SCALE (heads.waypoint_scales).
    mse = (sum((0.3 / (1.5 * i / 8)) ** 2 for i in range(1, 9)) + (0.4 / 0.4) ** 2) / 24
    assert out["mse"] == pytest.approx(mse, rel=1e-5)


def test_pure_pursuit_of_a_straight_roadbook_drives_straight():
    roadbook = np.zeros((2, 20, 2), np.float32)
    roadbook[:, :, 0] = np.linspace(2.0, 40.0, 20)
    plan = np.asarray(open_loop.follower(jnp.asarray(roadbook), 8))
    # 1.5 m a decision: where the follower is after 1..8 decisions.
    np.testing.assert_allclose(plan[:, :, 0], np.tile(1.5 * np.arange(1, 9), (2, 1)), atol=1e-4)
    np.testing.assert_allclose(plan[:, :, 1:], 0.0, atol=2e-4)


def test_pure_pursuit_of_an_offset_roadbook_converges_onto_it():
    roadbook = np.zeros((1, 20, 2), np.float32)
    roadbook[:, :, 0] = np.linspace(2.0, 40.0, 20)
    roadbook[:, :, 1] = 2.0                                      # the route 2 m to the left
    plan = np.asarray(open_loop.follower(jnp.asarray(roadbook), 8))[0]
    assert plan[0, 1] < 0.5 and plan[:, 1].max() < 2.15          # turning in gradually, barely overshooting
    np.testing.assert_allclose(plan[-1, 1], 2.0, atol=0.05)


def test_a_policy_that_sees_beats_grey_frames_and_pure_pursuit():
    """Each frame's brightness says where the walkway is (label lateral = (v - 128) / 100 m) while the
    roadbook runs straight ahead: the seeing policy is exact, its grey-frame self and pure pursuit
    are off by the label's lateral offset."""
    values = np.array([28, 78, 128, 178, 228], np.uint8)
    lateral = (values.astype(np.float32) - 128) / 100
    target = np.stack([_straight(12.0, y) for y in lateral])
    images = np.broadcast_to(values[:, None, None, None, None, None], (5, 1, 1, 2, 2, 3)).copy()
    roadbook = np.zeros((5, 20, 2), np.float32)
    roadbook[:, :, 0] = np.linspace(2.0, 40.0, 20)

    def predict(params, images, **_):
        y = (jnp.mean(images.astype(jnp.float32), axis=(1, 2, 3, 4, 5)) - 128) / 100 * params["gain"]
        trajectory = jnp.stack([jnp.tile(jnp.linspace(1.5, 12.0, 8), (len(y), 1)),
                                y[:, None] * jnp.linspace(1 / 8, 1.0, 8), jnp.zeros((len(y), 8))], -1)
        return heads.normalize(trajectory, SCALE)

    run = open_loop.make_errors_fn(predict, SCALE)
    norm_target = np.asarray(heads.normalize(jnp.asarray(target), SCALE))
    batch = {"images": images}
    cells = {"a": [{**batch, "roadbook": roadbook, "trajectory": norm_target}]}
    result = open_loop.check(run, {"gain": 1.0}, cells, keys=("images",))
    expected = float(np.abs(lateral).mean())                     # 0.6 m
    assert result["a"]["samples"] == 5
    assert result["a"]["lateral_m"] == pytest.approx(0.0, abs=1e-6)
    assert result["a"]["grey_lateral_m"] == pytest.approx(expected, abs=1e-5)
    assert result["a"]["follower_lateral_m"] == pytest.approx(expected, abs=2e-4)
    # A half-sighted policy errs by half the offset; the cells' mean weighs each cell the same.
    first = [{k: v[:1] for k, v in cells["a"][0].items()}]         # lateral -1 m: off by 0.5 m
    half = open_loop.check(run, {"gain": 0.5}, {"b": cells["a"], "c": first}, keys=("images",))
    assert half["b"]["lateral_m"] == pytest.approx(expected / 2, abs=1e-5)
    mean = open_loop.metrics(half)
    assert mean["open_loop_lateral_m"] == pytest.approx((expected / 2 + 0.5) / 2, abs=1e-5)
    assert set(mean) == {f"open_loop_{p}{e}" for p in open_loop.PREFIXES for e in open_loop.ERRORS}


def test_a_tiny_run_logs_and_plots_the_check(tmp_path, make_synthetic_data):
    config = config_lib.load_config("sft.py:tiny")
    with config.unlocked():
        config.steps = 4
        config.mesh.data = 1
        config.eval.at_end = False
        config.loss.videoqa_ratio = 0.0
        config.data.cache_dir = str(tmp_path / "cache")
        config.eval.open_loop.every = 2
        config.eval.open_loop.behaviours = ("noisy_expert",)
        config.eval.open_loop.max_samples = 6
    task = sft.make_task(config, make_data=make_synthetic_data("tiny", 4, 0))
    loop.train(config, tmp_path / "run", task, progress=False, devices=jax.devices()[:1])
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    checked = {r["step"]: r for r in rows if "open_loop_lateral_m" in r}
    assert sorted(checked) == [2, 4]
    for row in checked.values():
        assert all(np.isfinite(row[f"open_loop_{p}lateral_m"]) for p in open_loop.PREFIXES)
    # Pure pursuit does not depend on the params: the same at every check.
    assert checked[2]["open_loop_follower_lateral_m"] == checked[4]["open_loop_follower_lateral_m"]
    assert (tmp_path / "run" / "curves.png").stat().st_size > 0


def test_open_loop_values_are_checked_before_compute():
    for key, value in (("every", -1), ("episodes", 0), ("max_samples", 0), ("behaviours", ("bogus",)),
                       ("tasks", ())):
        config = config_lib.load_config("sft.py:tiny")
        with config.unlocked():
            config.eval.open_loop[key] = value
        with pytest.raises(ValueError, match=f"eval.open_loop.{key}"):
            config_lib.validate(config)
