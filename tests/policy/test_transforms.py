"""No train/serve skew: a training sample equals what a deployed policy builds from the same
observations, replayed step by step from a recorded episode."""
import dataclasses

import numpy as np
import pytest

from urbanvla_jax.data import episodes as E
from urbanvla_jax.data import pipeline as P
from urbanvla_jax.policy import transforms
from urbanvla_jax.policy.runtime import RuntimePolicy
from urbanvla_jax.policy.transforms import CameraHistory
from urbanvla_jax.text.tokenizer import Tokenizer
from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import recipe

STEPS, DT = 9, 0.5
# A nav-app route with a right turn 12 m ahead (the roadbook's text then holds a turn cue).
NAV = np.array([[-2.0, 0.4], [12.0, 0.4], [12.0, -30.0]])


def _pose(step):
    return np.array([0.8 * step, 0.05 * np.sin(step), -0.02 * step])


def _write_episode(root, num_waypoints, azimuths, rng):
    """One recorded episode: textured frames of 4 cameras at 50x70 (not the model's size), GNSS
    poses off the true ones, times a decision apart."""
    info = E.DatasetInfo(source="sim", split="test", num_waypoints=num_waypoints, decision_dt_s=DT,
                         cameras=tuple(E.CameraInfo(f"cam{i}", a, 50, 70, 90.0) for i, a in enumerate(azimuths)))
    writer = E.DatasetWriter(str(root), info)
    routes = {E.route_id(0, "reference"): NAV + [0.0, -0.4], E.route_id(0, "nav"): NAV}
    records = [E.StepRecord(
        images=rng.integers(0, 256, (len(azimuths), 50, 70, 3), dtype=np.uint8), pose=_pose(t).astype(np.float32),
        gnss_pose=(_pose(t) + [0.3, -0.2, 0.04]).astype(np.float32), reference_route_id=E.route_id(0, "reference"),
        nav_route_id=E.route_id(0, "nav"), action=np.zeros((num_waypoints, 3), np.float32),
        expert_trajectory=np.zeros((num_waypoints, 3), np.float32), reward_terms=E.RewardTerms(0.0, False, False),
        done=t == STEPS - 1, time_s=DT * t) for t in range(STEPS)]
    writer.write_episode(0, records, routes)
    writer.finalize(expected_episodes=1)
    return E.open_dataset(str(root)), records


@pytest.mark.parametrize("preset", ["tiny", "small"])
@pytest.mark.parametrize("roadbook_token", [False, True])
def test_a_training_sample_is_what_the_runtime_policy_builds(preset, roadbook_token, tmp_path):
    config = config_lib.load_config(f"configs/sft.py:{preset}")
    tokenizer, chat_format = recipe.text_setup(config)
    spec = dataclasses.replace(recipe.input_spec(config, recipe.model_config(config), chat_format),
                               roadbook_token=roadbook_token, frame_stride=2)
    dataset, records = _write_episode(tmp_path / "ds", spec.num_waypoints, spec.azimuths, np.random.default_rng(0))
    pipe = P.PipelineConfig(inputs=spec, datasets=((dataset.root, 1.0),), htl_probability=0.0, shuffle=False,
                            tokenizer_json=tokenizer.to_json())
    sampler = P.NavigationSampler(dataset, pipe, tokenizer)
    policy = RuntimePolicy(spec, Tokenizer.from_json(tokenizer.to_json()), act=None)
    policy.reset(1)
    route = dataset.route(E.route_id(0, "nav"))
    for step, record in enumerate(records):
        served = policy.inputs({"images": record.images[None], "gnss_pose": record.gnss_pose[None],
                                "nav_route": route[None], "nav_route_len": np.array([len(route)])})
        trained = sampler.sample(step, np.random.default_rng(step))
        assert set(trained) - {"trajectory"} == set(served) == set(spec.model_keys)
        for key in spec.model_keys:
            np.testing.assert_array_equal(trained[key], served[key][0], err_msg=f"{key} at step {step}")
            assert trained[key].dtype == served[key].dtype, key
    assert served["frame_mask"][0].sum() == spec.num_frames          # the window was full at the end
    assert not np.array_equal(served["images"][0, -1], served["images"][0, -2])


def test_a_rejected_observation_leaves_the_camera_history_as_it_was(input_spec):
    spec = input_spec(num_frames=2)
    tokenizer = Tokenizer.default()
    rng = np.random.default_rng(0)
    route = np.stack([np.linspace(0.0, 30.0, 16), np.zeros(16)], -1)[None]
    frames = [rng.integers(0, 256, (1, 4, 64, 64, 3), dtype=np.uint8) for _ in range(3)]

    def obs(images, **fields):
        return {"images": images, "gnss_pose": np.zeros((1, 3)), "nav_route": route,
                "nav_route_len": np.array([16]), **fields}

    history = CameraHistory(spec)
    history.reset(1)
    transforms.decision_inputs(spec, tokenizer, history, obs(frames[0]))
    before = history.images.copy()
    for bad, problem in [({"nav_route": np.zeros((1, 16, 2))}, "at least 2 distinct points"),
                         ({"gnss_pose": np.array([["0", "0", "0"]])}, "observation.gnss_pose: expected numbers"),
                         ({"nav_route_len": np.array([np.nan])}, "observation.nav_route_len: expected finite")]:
        with pytest.raises(ValueError, match=problem):
            transforms.decision_inputs(spec, tokenizer, history, obs(frames[1], **bad))
        np.testing.assert_array_equal(history.images, before)
        assert history.seen.tolist() == [1]
    inputs = transforms.decision_inputs(spec, tokenizer, history, obs(frames[2]))
    np.testing.assert_array_equal(inputs["images"][0, :, :4], np.stack([frames[0][0], frames[2][0]]))
    assert inputs["frame_mask"].tolist() == [[True, True]]
