"""No train/serve skew: a training sample equals what a deployed policy builds from the same
observations, replayed step by step from a recorded episode."""
import dataclasses
import functools

import numpy as np
import pytest

from urbanvla_jax.data import episodes as E
from urbanvla_jax.data import pipeline as P
from urbanvla_jax.keys import IMAGE_TIME_KEY
from urbanvla_jax.models import heads, presets
from urbanvla_jax.policy import transforms
from urbanvla_jax.policy.checkpoint import PolicyRecord
from urbanvla_jax.policy.runtime import RuntimePolicy
from urbanvla_jax.policy.transforms import CameraHistory
from urbanvla_jax.text.tokenizer import Tokenizer
from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import recipe

STEPS, DT = 9, 0.5
# A nav-app route with a right turn 12 m ahead (the roadbook's text then holds a turn cue).
NAV = np.array([[-2.0, 0.4], [12.0, 0.4], [12.0, -30.0]])
# Capture times of a robot whose frames come with jitter, one tick (2.5 s) skipped: seconds.
JITTERED = np.array([0.0, 0.47, 1.06, 1.49, 2.03, 3.02, 3.51, 3.98, 4.52])


def _pose(step):
    return np.array([0.8 * step, 0.05 * np.sin(step), -0.02 * step])


def _write_episode(root, num_waypoints, azimuths, rng, clock=None):
    """One recorded episode: textured frames of 4 cameras at 50x70 (not the model's size), GNSS
    poses off the true ones, captured at ``clock`` (STEPS,) seconds on the robot's clock (None: a
    decision apart) and recorded, as ``serving.robot`` records them, at ``time_s = clock - clock[0]``."""
    clock = DT * np.arange(STEPS) if clock is None else clock
    info = E.DatasetInfo(source="sim", split="test", num_waypoints=num_waypoints, decision_dt_s=DT,
                         cameras=tuple(E.CameraInfo(f"cam{i}", a, 50, 70, 90.0) for i, a in enumerate(azimuths)))
    writer = E.DatasetWriter(str(root), info)
    routes = {E.route_id(0, "reference"): NAV + [0.0, -0.4], E.route_id(0, "nav"): NAV}
    records = [E.StepRecord(
        images=rng.integers(0, 256, (len(azimuths), 50, 70, 3), dtype=np.uint8), pose=_pose(t).astype(np.float32),
        gnss_pose=(_pose(t) + [0.3, -0.2, 0.04]).astype(np.float32), reference_route_id=E.route_id(0, "reference"),
        nav_route_id=E.route_id(0, "nav"), action=np.zeros((num_waypoints, 3), np.float32),
        expert_trajectory=np.zeros((num_waypoints, 3), np.float32), reward_terms=E.RewardTerms(0.0, False, False),
        done=t == STEPS - 1, time_s=float(clock[t] - clock[0])) for t in range(STEPS)]
    writer.write_episode(0, records, routes)
    writer.finalize(expected_episodes=1)
    return E.open_dataset(str(root)), records


def _spec(preset, roadbook_token, instruction="roadbook"):
    """(InputSpec of the preset with frames 2 decisions apart and this instruction, its tokenizer)."""
    config = config_lib.load_config(f"configs/sft.py:{preset}")
    tokenizer, chat_format = recipe.text_setup(config)
    spec = dataclasses.replace(recipe.input_spec(config, recipe.model_config(config), chat_format),
                               roadbook_token=roadbook_token, frame_stride=2, instruction=instruction,
                               max_tokens=160)
    return spec, tokenizer


def _replay(spec, tokenizer, root, clock=None, *, image_time=False):
    """[(training sample, served inputs with the batch axis)] of every step of a recorded episode
    (``_write_episode``) served by a ``RuntimePolicy``; with ``image_time``, each observation
    carries its step's capture time ``clock[t]``."""
    dataset, records = _write_episode(root, spec.num_waypoints, spec.azimuths, np.random.default_rng(0), clock)
    pipe = P.PipelineConfig(inputs=spec, datasets=((dataset.root, 1.0),), htl_probability=0.0, shuffle=False,
                            tokenizer_json=tokenizer.to_json())
    sampler = P.NavigationSampler(dataset, pipe, tokenizer)
    policy = RuntimePolicy(spec, Tokenizer.from_json(tokenizer.to_json()), act=None)
    policy.reset(1)
    route = dataset.route(E.route_id(0, "nav"))
    pairs = []
    for step, record in enumerate(records):
        observation = {"images": record.images[None], "gnss_pose": record.gnss_pose[None],
                       "nav_route": route[None], "nav_route_len": np.array([len(route)])}
        if image_time:
            observation[IMAGE_TIME_KEY] = np.array([clock[step]])
        pairs.append((sampler.sample(step, np.random.default_rng(step)), policy.inputs(observation)))
    return pairs


def _assert_equal(trained, served, keys, step):
    for key in keys:
        np.testing.assert_array_equal(trained[key], served[key][0], err_msg=f"{key} at step {step}")
        assert trained[key].dtype == served[key].dtype, key


@pytest.mark.parametrize("preset", ["tiny", "small"])
@pytest.mark.parametrize("roadbook_token, instruction", [(False, "roadbook"), (True, "roadbook"),
                                                         (True, "turn_cue")])
def test_a_training_sample_is_what_the_runtime_policy_builds(preset, roadbook_token, instruction, tmp_path):
    spec, tokenizer = _spec(preset, roadbook_token, instruction)
    pairs = _replay(spec, tokenizer, tmp_path / "ds")
    for step, (trained, served) in enumerate(pairs):
        assert set(trained) - {"trajectory"} == set(served) == set(spec.model_keys)
        _assert_equal(trained, served, spec.model_keys, step)
    assert served["frame_mask"][0].sum() == spec.num_frames          # the window was full at the end
    assert not np.array_equal(served["images"][0, -1], served["images"][0, -2])


# The robot's clock: from the episode's start, or an uptime / epoch clock (recorded time_s are
# then differences of its readings, as the served frame times are).
@pytest.mark.parametrize("origin", [0.0, 3_871.25, 1.7e9])
def test_jittered_frames_are_served_at_their_recorded_times(origin, tmp_path):
    spec, tokenizer = _spec("small", True)
    clock = origin + JITTERED
    pairs = _replay(spec, tokenizer, tmp_path / "ds", clock, image_time=True)
    nominal = transforms.nominal_frame_times(spec.num_frames, spec.frame_stride, spec.decision_dt_s)
    for step, (trained, served) in enumerate(pairs):
        _assert_equal(trained, served, spec.model_keys, step)
    assert served["frame_mask"][0].all()
    np.testing.assert_allclose(served["frame_time"][0], JITTERED[[2, 4, 6, 8]] - JITTERED[8], atol=1e-5)
    assert not np.array_equal(served["frame_time"][0], nominal)       # the test can fail


def test_without_image_time_frames_stay_at_their_nominal_times(tmp_path):
    spec, tokenizer = _spec("small", True)
    pairs = _replay(spec, tokenizer, tmp_path / "ds", 100.0 + JITTERED)
    nominal = transforms.nominal_frame_times(spec.num_frames, spec.frame_stride, spec.decision_dt_s)
    for step, (trained, served) in enumerate(pairs):
        np.testing.assert_array_equal(served["frame_time"][0], nominal, err_msg=f"step {step}")
        _assert_equal(trained, served, set(spec.model_keys) - {"frame_time"}, step)
    assert not np.array_equal(trained["frame_time"], nominal)         # training saw the jitter


def test_a_frame_is_at_its_capture_time_only_when_it_and_the_newest_have_one():
    nominal = transforms.nominal_frame_times(4, 1, 0.5)
    mask = np.array([False, True, True, True])
    times = transforms.frame_times(nominal, np.array([9.0, 10.2, np.nan, 11.0]), mask)
    assert times.dtype == np.float32
    np.testing.assert_array_equal(times, np.array([-1.5, np.float32(10.2 - 11.0), -0.5, 0.0], np.float32))
    np.testing.assert_array_equal(transforms.frame_times(nominal, np.array([9.0, 10.2, 10.6, np.nan]), mask),
                                  nominal)


def test_the_camera_history_keeps_each_frame_s_capture_time(input_spec):
    spec = input_spec(num_frames=3, frame_stride=1)
    history = CameraHistory(spec)
    history.reset(2)
    frames = np.zeros((2, 4, 64, 64, 3), np.uint8)
    history.push(frames)                                  # no capture times
    history.push(frames, np.array([5.0, 7.0]))
    np.testing.assert_array_equal(history.window_times(), [[np.nan, np.nan, 5.0], [np.nan, np.nan, 7.0]])
    after = history.pushed(frames, np.array([5.4, 7.6]))
    np.testing.assert_array_equal(history.window_times()[:, -1], [5.0, 7.0])   # left as it was
    np.testing.assert_array_equal(after.window_times(), [[np.nan, 5.0, 5.4], [np.nan, 7.0, 7.6]])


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
    before, times = history.images.copy(), history.times.copy()
    for bad, problem in [({"nav_route": np.zeros((1, 16, 2))}, "at least 2 distinct points"),
                         ({"gnss_pose": np.array([["0", "0", "0"]])}, "observation.gnss_pose: expected numbers"),
                         ({"nav_route_len": np.array([np.nan])}, "observation.nav_route_len: expected a whole number"),
                         ({"image_time": np.array([1.0, 1.5])}, r"observation.image_time: expected \(1,\) float"),
                         ({"image_time": np.array([3])}, r"observation.image_time: expected \(1,\) float"),
                         ({"image_time": 2.5}, r"observation.image_time: expected \(1,\) float"),
                         ({"image_time": [[1.0], [2.0, 3.0]]}, "observation.image_time: expected .* ragged"),
                         ({"image_time": np.array([np.inf])}, "observation.image_time: capture times must be finite")]:
        with pytest.raises(ValueError, match=problem):
            transforms.decision_inputs(spec, tokenizer, history, obs(frames[1], **bad))
        np.testing.assert_array_equal(history.images, before)
        np.testing.assert_array_equal(history.times, times)
        assert history.seen.tolist() == [1]
    inputs = transforms.decision_inputs(spec, tokenizer, history, obs(frames[2]))
    np.testing.assert_array_equal(inputs["images"][0, :, :4], np.stack([frames[0][0], frames[2][0]]))
    assert inputs["frame_mask"].tolist() == [[True, True]]


# A straight 30 m route of 16 points along +x, metres.
STRAIGHT = np.stack([np.linspace(0.0, 30.0, 16), np.zeros(16)], -1)
_WORLD = r"must be finite world metres, \|x\| and \|y\| at most 1,000,000 m from the frame's origin, got "
_LENGTH = (r"observation.nav_route_len: expected a whole number of route points from 2 to 16 "
           r"\(the points nav_route holds\)")
# Each observation out of its physical range (fields of one robot's batch of 1), and the start of
# the error naming its field.
OUT_OF_RANGE = {
    "far pose": ({"gnss_pose": [[1e300, 0.0, 0.0]]},
                 rf"observation.gnss_pose: x, y {_WORLD}\[1e\+300, 0.0\] at gnss_pose\[0\]"),
    "pose past the bound": ({"gnss_pose": [[0.0, -1.5e6, 0.0]]}, r"observation.gnss_pose: x, y .*\[0.0, -1500000.0\]"),
    "infinite pose": ({"gnss_pose": [[np.inf, 0.0, 0.0]]}, r"observation.gnss_pose: x, y .*got \[inf, 0.0\]"),
    "NaN yaw": ({"gnss_pose": [[0.0, 0.0, np.nan]]},
                r"observation.gnss_pose: yaw must be finite radians, got nan at gnss_pose\[0, 2\]"),
    "far route point": ({"nav_route": [np.where(np.arange(16)[:, None] == 1, 2e6, STRAIGHT)]},
                        rf"observation.nav_route: points {_WORLD}\[2000000.0, 2000000.0\] at nav_route\[0, 1\]"),
    "NaN route point": ({"nav_route": [np.where(np.arange(16)[:, None] == 3, np.nan, STRAIGHT)]},
                        r"observation.nav_route: points .*got \[nan, nan\] at nav_route\[0, 3\]"),
    "length past the points": ({"nav_route_len": [17]}, rf"{_LENGTH}, got 17 at nav_route_len\[0\]"),
    "negative length": ({"nav_route_len": [-3]}, rf"{_LENGTH}, got -3 "),
    "one point": ({"nav_route_len": [1]}, rf"{_LENGTH}, got 1 "),
    "fractional length": ({"nav_route_len": [2.5]}, rf"{_LENGTH}, got 2.5 "),
    "identical points": ({"nav_route": np.full((1, 16, 2), 7.0)},
                         r"observation.nav_route: expected at least 2 distinct points among its first 16 "
                         r"\(nav_route_len\), got 16 that coincide at \[7.0, 7.0\] in nav_route\[0\]"),
    "identical points in the length": ({"nav_route": [np.where(np.arange(16)[:, None] < 2, 0.0, STRAIGHT + 1.0)],
                                        "nav_route_len": [2]}, r"observation.nav_route: .* among its first 2 "),
    "points closer than a float64 step": ({"nav_route": [[[0.0, 0.0], [1e-300, 0.0]]], "nav_route_len": [2]},
                                          r"observation.nav_route: expected at least 2 distinct points"),
    "infinite turn": ({"turns": [[[np.inf, 2.0, 1.0]]]},
                      rf"observation.turns: x, y of a turn .*{_WORLD}\[inf, 2.0\] at turns\[0, 0\]"),
    "far turn after padding": ({"turns": [[[np.nan, np.nan, np.nan], [5.0, 1e7, -1.0]]]},
                               r"observation.turns: x, y of a turn .*got \[5.0, 10000000.0\] at turns\[0, 1\]"),
    "turn of no direction": ({"turns": [[[10.0, 0.0, np.nan]]]},
                             r"observation.turns: direction must be finite \(\+1 left, -1 right, 0 none\), got nan "
                             r"at turns\[0, 0, 2\]"),
    "infinite capture time": ({"image_time": [np.inf]},
                              r"observation.image_time: capture times must be finite seconds, got inf "
                              r"at image_time\[0\]"),
}


def _straight_observation(**fields):
    """One robot's observation at the start of the ``STRAIGHT`` route, heading +x, ``fields`` replaced."""
    return {"images": np.zeros((1, 4, 64, 64, 3), np.uint8), "gnss_pose": np.zeros((1, 3)), "nav_route": STRAIGHT[None],
            "nav_route_len": np.array([16]), **{k: np.asarray(v) for k, v in fields.items()}}


@pytest.mark.parametrize("fields, problem", OUT_OF_RANGE.values(), ids=OUT_OF_RANGE.keys())
def test_an_observation_out_of_its_physical_range_is_refused_naming_the_field(input_spec, fields, problem):
    spec = input_spec(num_frames=2)
    history = CameraHistory(spec)
    history.reset(1)
    with pytest.raises(ValueError, match=f"^{problem}"):
        transforms.next_inputs(spec, Tokenizer.default(), history, _straight_observation(**fields), batch_size=1)


def test_observations_at_the_edges_of_their_range_give_finite_inputs(input_spec):
    spec = input_spec(num_frames=2)
    history = CameraHistory(spec)
    history.reset(1)
    edge = transforms.WORLD_EXTENT_M
    cases = [{"gnss_pose": [[edge, -edge, 1e300]]},                              # any finite yaw
             {"nav_route": [[[-edge, -edge], [edge, edge]]], "nav_route_len": [2], "gnss_pose": [[edge, -edge, 0.0]]},
             # A point closer to the one before than float64 resolves at 100 m is dropped, not divided by.
             {"nav_route": [[[0.0, 0.0], [100.0, 0.0], [100.0, 1e-15], [100.0, 50.0]]], "nav_route_len": [4]},
             {"nav_route_len": [2]},                                              # the padding ignored
             {"turns": [[[np.nan, np.nan, 0.0], [12.0, 0.0, -1.0], [0.0, 0.0, 0.0]]]}]
    for fields in cases:
        inputs, _ = transforms.next_inputs(spec, Tokenizer.default(), history, _straight_observation(**fields),
                                           batch_size=1)
        assert np.all(np.isfinite(inputs["roadbook"])), fields


def test_waypoint_scales_grow_with_time_as_the_models_do():
    scales = transforms.waypoint_scales((12.0, 4.0, 1.9), 4)
    np.testing.assert_allclose(scales, [[3.0, 1.0, 0.475], [6.0, 2.0, 0.95], [9.0, 3.0, 1.425], [12.0, 4.0, 1.9]],
                               rtol=1e-6)
    np.testing.assert_allclose(np.asarray(heads.waypoint_scales((12.0, 4.0, 1.9), 4)), scales, rtol=1e-6)


def test_a_record_without_a_trajectory_kind_is_refused_naming_the_field():
    spec = transforms.InputSpec(num_frames=2, frame_stride=1, decision_dt_s=0.5, image_size=(8, 8), azimuths=(0.0,),
                                num_cameras=1, max_tokens=8, roadbook_horizon_m=40.0, roadbook_step_m=2.0,
                                roadbook_token=True, num_waypoints=8, trajectory_scale=(12.0, 4.0, 1.9))
    data = spec.to_dict()
    assert transforms.InputSpec.from_dict(data) == spec
    del data["trajectory_kind"]
    with pytest.raises(ValueError, match="trajectory_kind.*arc labels"):
        transforms.InputSpec.from_dict(data)
    with pytest.raises(ValueError, match="trajectory_kind"):
        transforms.InputSpec(**{**spec.to_dict(), "trajectory_kind": "arc"})


def test_the_instruction_form_decides_the_instruction_tokens(input_spec):
    tokenizer = Tokenizer.default()
    route, pose = np.array([[0.0, 0.0], [30.0, 0.0], [30.0, -50.0]]), np.zeros(3)

    def tokens(spec):
        built = transforms.model_inputs(spec, tokenizer, images=np.zeros((4, 4, 8, 8, 3), np.uint8),
                                        frame_mask=np.ones(4, bool), frame_time=np.zeros(4, np.float32),
                                        azimuths=spec.azimuths, pose=pose, route_xy=route)
        return built["tokens"][built["token_mask"]].tolist(), built["roadbook"]

    cue, cue_roadbook = tokens(input_spec(instruction="turn_cue", max_tokens=24))
    paper, paper_roadbook = tokens(input_spec())
    assert cue == tokenizer.encode("Turn right in 30 meters.")
    written = tokenizer.decode(paper)
    assert len(paper) > 80 and written.startswith("Route: (2, 0) (4, 0)")
    assert written.endswith("Turn right in 30 meters.")
    np.testing.assert_array_equal(cue_roadbook, paper_roadbook)       # the waypoints, as numbers
    with pytest.raises(ValueError, match="writes no waypoints.*roadbook_token=True"):
        input_spec(instruction="turn_cue", roadbook_token=False)
    with pytest.raises(ValueError, match="instruction: expected one of"):
        input_spec(instruction="waypoints")
    older = {k: v for k, v in input_spec().to_dict().items() if k != "instruction"}
    assert transforms.InputSpec.from_dict(older).instruction == "roadbook"    # records before the choice


def test_a_turn_cue_that_could_be_cut_is_refused_before_training(input_spec):
    tokenizer = Tokenizer.default()
    longest = tokenizer.encode("Turn right in 40 meters. The destination is 40 meters ahead.")
    assert transforms.longest_turn_cue_tokens(tokenizer) == len(longest) == 14
    model = presets.get("small")
    spec = functools.partial(input_spec, instruction="turn_cue", trajectory_scale=model.trajectory_scale)
    PolicyRecord.create(model, spec(max_tokens=14), tokenizer)
    with pytest.raises(ValueError, match="longest turn-cue instruction takes 14 tokens.*max_tokens is 13"):
        PolicyRecord.create(model, spec(max_tokens=13), tokenizer)
