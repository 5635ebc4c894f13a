"""Navigation / IQL / VideoQA pipelines on hand-made datasets whose values the tests recompute."""
import dataclasses
import re

import numpy as np
import pytest

from urbanvla_jax.data import episodes as E
from urbanvla_jax.data import pipeline as P
from urbanvla_jax.data import videoqa
from urbanvla_jax.policy.transforms import InputSpec
from urbanvla_jax.text.tokenizer import Tokenizer

SCALE = (2.0, 1.0, 0.5)
N = 4  # waypoints of the hand dataset (conftest)
WAYPOINT_SCALES = np.arange(1, N + 1)[:, None] / N * np.array(SCALE)   # waypoint i's: i / N of SCALE


SPEC_FIELDS = {f.name for f in dataclasses.fields(InputSpec)}


def _config(paths, **kw):
    """A pipeline over ``paths``; keywords that are ``InputSpec`` fields go to its spec."""
    spec = dict(num_frames=3, frame_stride=1, decision_dt_s=0.5, image_size=(16, 16), azimuths=(0.0,),
                num_cameras=4, max_tokens=160, roadbook_horizon_m=40.0, roadbook_step_m=2.0, roadbook_token=True,
                num_waypoints=N, trajectory_scale=SCALE)
    spec.update({k: kw.pop(k) for k in list(kw) if k in SPEC_FIELDS})
    base = dict(inputs=InputSpec(**spec), datasets=tuple((p, 1.0) for p in paths), batch_size=4, seed=3,
                read_threads=1, prefetch_buffer=2)
    base.update(kw)
    return P.PipelineConfig(**base)


def _sampler(path, **kw):
    config = _config([path], **kw)
    return P.NavigationSampler(E.open_dataset(path), config, Tokenizer.default())


def test_batch_shapes_and_dtypes(hand_dataset):
    batch = next(iter(P.make_pipeline(_config([hand_dataset]))))
    expected = {"images": ((4, 3, 4, 16, 16, 3), np.uint8), "frame_mask": ((4, 3), np.bool_),
                "frame_time": ((4, 3), np.float32), "azimuth": ((4, 4), np.float32),
                "camera_mask": ((4, 4), np.bool_), "tokens": ((4, 160), np.int32),
                "token_mask": ((4, 160), np.bool_), "roadbook": ((4, 20, 2), np.float32),
                "trajectory": ((4, N, 3), np.float32)}
    assert {k: (v.shape, v.dtype) for k, v in batch.items()} == expected
    np.testing.assert_allclose(batch["azimuth"][0], [0.0, np.pi / 2, 0.0, 0.0], atol=1e-7)
    assert batch["camera_mask"].tolist() == [[True, True, False, False]] * 4
    assert not batch["images"][:, :, 2:].any()          # padded cameras are blank


def test_window_of_frames_and_padding(hand_dataset):
    sampler = _sampler(hand_dataset, htl_probability=0.0)
    rng = np.random.default_rng(0)
    s = sampler.sample(20 + 5, rng)                       # episode 1, step 5
    # Frames at steps 3, 4, 5, oldest first; red = 10 * step + 1, green = 100 * camera + 50 * episode.
    assert s["images"][:, 0, 0, 0].tolist() == [[31, 50, 0], [41, 50, 0], [51, 50, 0]]
    assert s["images"][2, 1, 5, 5].tolist() == [51, 150, 0]
    np.testing.assert_allclose(s["frame_time"], [-1.0, -0.5, 0.0])
    s = sampler.sample(1, rng)                            # episode 0, step 1: one frame before the start
    assert s["frame_mask"].tolist() == [False, True, True]
    assert not s["images"][0].any() and s["images"][1, 0, 0, 0, 0] == 1
    np.testing.assert_allclose(s["frame_time"], [-1.0, -0.5, 0.0])


def test_roadbook_and_trajectory_match_the_poses(hand_dataset, hand):
    sampler = _sampler(hand_dataset, htl_probability=0.0)
    step = 5
    s = sampler.sample(step, np.random.default_rng(0))
    # Target: the future poses (hand SE(2) in conftest) divided by the scales, waypoint i's i / N of SCALE.
    np.testing.assert_allclose(s["trajectory"] * WAYPOINT_SCALES, hand.future(step), atol=1e-5)
    np.testing.assert_allclose(s["trajectory"][0], [1.5 / (2.0 / N), 0.0, 0.0], atol=1e-6)
    # Roadbook at the GNSS pose (7.8, -0.2, yaw 0.05) on the nav route (y = 1 leg, then north at x = 20):
    # its projection is at arc 7.8; waypoint i at arc 7.8 + 2 (i + 1).
    gx, gy, gyaw = hand.true_pose(step) + hand.GNSS_OFFSET
    arcs = 7.8 + 2.0 * np.arange(1, 21)
    world = np.where(arcs[:, None] <= 20.0, np.stack([arcs, np.ones(20)], -1),
                     np.stack([np.full(20, 20.0), 1.0 + arcs - 20.0], -1))
    c, si = np.cos(gyaw), np.sin(gyaw)
    d = world - [gx, gy]
    hand = np.stack([c * d[:, 0] + si * d[:, 1], -si * d[:, 0] + c * d[:, 1]], -1)
    text = Tokenizer.default().decode(s["tokens"][s["token_mask"]].tolist())
    pairs = np.array(re.findall(r"\((-?\d+), (-?\d+)\)", text), float)
    assert pairs.shape == (20, 2)
    assert np.all(np.abs(pairs - hand) <= 0.5 + 1e-6), (pairs, hand)
    # The same waypoints unrounded, for the numeric roadbook token.
    assert s["roadbook"].shape == (20, 2) and s["roadbook"].dtype == np.float32
    np.testing.assert_allclose(s["roadbook"], hand, atol=1e-4)
    turn = re.search(r"Turn (left|right) in (\d+) meters", text)
    assert turn.group(1) == "left" and abs(int(turn.group(2)) - (20.0 - 7.8)) <= 1.5
    assert not s["token_mask"][len(Tokenizer.default().encode(text)):].any()


def test_roadbook_shift_translates_the_route_only(hand_dataset, hand):
    radius = 3.0
    plain = _sampler(hand_dataset, htl_probability=0.0).sample(5, np.random.default_rng(0))
    shifted = _sampler(hand_dataset, htl_probability=0.0, roadbook_shift_m=radius).sample(5, np.random.default_rng(0))
    np.testing.assert_array_equal(shifted["trajectory"], plain["trajectory"])     # labels untouched
    # Back to world metres at the GNSS pose: the waypoints lie on the nav route (y = 1 leg, then
    # x = 20 north) moved by one vector v with 0 < |v| <= radius.
    gx, gy, gyaw = hand.true_pose(5) + hand.GNSS_OFFSET
    c, si = np.cos(gyaw), np.sin(gyaw)
    ego = shifted["roadbook"].astype(np.float64)
    world = np.stack([gx + c * ego[:, 0] - si * ego[:, 1], gy + si * ego[:, 0] + c * ego[:, 1]], -1)
    v = np.array([np.median(world[-3:, 0]) - 20.0, np.median(world[:3, 1]) - 1.0])
    assert 0.0 < np.linalg.norm(v) <= radius
    corner = np.array([20.0, 1.0]) + v
    on_first_leg = np.abs(world[:, 1] - corner[1]) < 1e-3
    on_second_leg = (np.abs(world[:, 0] - corner[0]) < 1e-3) & (world[:, 1] >= corner[1] - 1e-3)
    assert np.all(on_first_leg | on_second_leg) and on_first_leg[0] and on_second_leg[-1]
    assert not np.allclose(shifted["roadbook"], plain["roadbook"])


def test_roadbook_shift_is_uniform_over_the_disc(hand_dataset):
    sampler = _sampler(hand_dataset, roadbook_shift_m=2.0)
    route = np.array([[0.0, 0.0], [10.0, 0.0]], np.float32)
    rng = np.random.default_rng(4)
    shifts = np.stack([sampler.shift_route(route, rng)[0] for _ in range(4000)])
    radii = np.linalg.norm(shifts, axis=1)
    assert radii.max() <= 2.0 + 1e-6
    # Uniform over a disc of radius R: E|v| = 2R/3, P(|v| < R/2) = 1/4.
    assert abs(radii.mean() - 4.0 / 3.0) < 0.03 and abs(np.mean(radii < 1.0) - 0.25) < 0.03
    assert np.all(np.abs(shifts.mean(axis=0)) < 0.05)
    assert _sampler(hand_dataset).shift_route(route, rng) is route           # 0: no shift
    with pytest.raises(ValueError, match="roadbook_shift_m: expected >= 0"):
        _config([hand_dataset], roadbook_shift_m=-1.0)


def test_htl_routes_are_lifted_once_per_episode_from_the_ground_truth(hand_dataset, hand):
    sampler = _sampler(hand_dataset, htl_probability=1.0, htl_routes=3)
    routes = {}
    for _step in (0, 2, 17, 19):                  # the same routes up to the episode's last step
        for seed in range(12):
            route, key = sampler.choose_route(0, np.random.default_rng(seed))
            assert key[:2] == ("htl", 0) and 0 <= key[2] < 3
            routes.setdefault(key, route)
            np.testing.assert_array_equal(route, routes[key])
    assert len(routes) == 3
    # Each lies near the whole reference L (HTL corridor 4 m plus resampling slack), spans it from
    # start to end and keeps its corner: its points reach both legs' far ends.
    legs = np.linspace(0, 1, 200)[:, None]
    truth = np.concatenate([hand.REFERENCE[0] + legs * (hand.REFERENCE[1] - hand.REFERENCE[0]),
                            hand.REFERENCE[1] + legs * (hand.REFERENCE[2] - hand.REFERENCE[1])])
    for route in routes.values():
        gap = np.min(np.linalg.norm(route[:, None] - truth[None], axis=-1), axis=1)
        assert gap.max() < 4.5
        assert np.linalg.norm(route[0] - hand.REFERENCE[0]) < 4.5
        assert np.linalg.norm(route[-1] - hand.REFERENCE[2]) < 4.5
    first, second = list(routes.values())[:2]
    assert first.shape != second.shape or not np.allclose(first, second)
    # Lifted with the pipeline's seed: another seed, other routes.
    other = _sampler(hand_dataset, htl_probability=1.0, htl_routes=3, seed=4).lifted_route(0, 0)
    mine = sampler.lifted_route(0, 0)
    assert other.shape != mine.shape or not np.allclose(other, mine)


def test_htl_probability_and_route_source_change_the_batches(hand_dataset, hand):
    nav = _sampler(hand_dataset, htl_probability=0.0)
    lifted = _sampler(hand_dataset, htl_probability=1.0)
    for step in (3, 9):
        a, b = nav.sample(step, np.random.default_rng(0)), lifted.sample(step, np.random.default_rng(0))
        np.testing.assert_array_equal(a["images"], b["images"])
        np.testing.assert_array_equal(a["trajectory"], b["trajectory"])
        # The nav-app roadbook lies on NAV (its first leg at y = 1) in the world frame; HTL's does not.
        gx, gy, gyaw = hand.true_pose(step) + hand.GNSS_OFFSET
        c, si = np.cos(gyaw), np.sin(gyaw)
        for s, on_nav in ((a, True), (b, False)):
            ego = s["roadbook"].astype(np.float64)
            world = np.stack([gx + c * ego[:, 0] - si * ego[:, 1], gy + si * ego[:, 0] + c * ego[:, 1]], -1)
            first_leg = world[world[:, 0] < 19.0]
            assert len(first_leg) > 0
            assert np.allclose(first_leg[:, 1], 1.0, atol=1e-3) == on_nav
        assert not np.array_equal(a["tokens"], b["tokens"])


def test_iql_transition(hand_dataset, hand):
    sampler = _sampler(hand_dataset, htl_probability=0.0, mode="iql")
    rng = np.random.default_rng(0)
    s = sampler.sample(4, rng)                            # collision at step 4
    assert s["reward"] == pytest.approx(0.5 * 1.5 / 50 - 1.0) and not s["done"]
    np.testing.assert_allclose(s["action"] * WAYPOINT_SCALES, hand.future(4) + [0.1, 0, 0], atol=1e-5)
    assert s["next_images"][:, 0, 0, 0, 0].tolist() == [31, 41, 51]   # window at step 5
    assert s["next_frame_mask"].all()
    assert sampler.sample(6, rng)["reward"] == pytest.approx(0.5 * 1.5 / 50 - 1.0)   # deviation
    assert sampler.sample(7, rng)["reward"] == pytest.approx(0.5 * 1.5 / 50)
    last = sampler.sample(19, rng)
    assert last["done"] and last["next_images"][-1, 0, 0, 0, 0] == 191   # terminal: s' repeats s
    truncated = _sampler(hand.write(hand_dataset + "_cut", episodes=1, terminal=False), mode="iql")
    assert truncated.sample(19, rng) is None and not truncated.sample(18, rng)["done"]
    weighted = _sampler(hand_dataset, htl_probability=0.0, mode="iql", reward_weights=(1.0, 2.0, 0.0))
    assert weighted.sample(4, rng)["reward"] == pytest.approx(1.5 / 50 - 2.0)


def test_restore_from_iterator_state(hand_dataset):
    config = _config([hand_dataset], htl_probability=0.5)
    it = iter(P.make_pipeline(config))
    for _ in range(3):
        next(it)
    state = it.get_state()
    expected = [next(it) for _ in range(4)]
    restored = iter(P.make_pipeline(config))
    restored.set_state(state)
    for want in expected:
        got = next(restored)
        for key in want:
            np.testing.assert_array_equal(got[key], want[key], err_msg=key)
    # A different seed gives a different order.
    other = next(iter(P.make_pipeline(_config([hand_dataset], seed=4))))
    assert not np.array_equal(other["images"], expected[0]["images"])


def test_sft_videoqa_pipeline_restores_through_orbax(hand_dataset, tmp_path):
    import grain
    import orbax.checkpoint as ocp

    frames = np.arange(4 * 8 * 8 * 3, dtype=np.uint8).reshape(4, 8, 8, 3)
    examples = [videoqa.VideoQAExample(frames + i, np.linspace(-1.5, 0, 4).astype(np.float32), "q?", a, "c", str(i))
                for i, a in enumerate(["yes", "no", "left"] * 3)]
    videoqa.write_videoqa(str(tmp_path / "qa"), examples, source="sim")
    config = _config([hand_dataset], videoqa_datasets=((str(tmp_path / "qa"), 1.0),), videoqa_batch_size=2,
                     videoqa_max_tokens=24, htl_probability=0.5)
    it = iter(P.make_pipeline(config))
    next(it)
    manager = ocp.CheckpointManager(str(tmp_path / "ckpt"),
                                    item_handlers={"data": grain.checkpoint.CheckpointHandler()})
    manager.save(1, args=ocp.args.Composite(data=grain.checkpoint.CheckpointSave(it)))
    manager.wait_until_finished()
    expected = [next(it) for _ in range(3)]
    restored = iter(P.make_pipeline(config))
    manager.restore(1, args=ocp.args.Composite(data=grain.checkpoint.CheckpointRestore(restored)))
    for want in expected:
        got = next(restored)
        for stream in ("navigation", "videoqa"):
            for key in want[stream]:
                np.testing.assert_array_equal(got[stream][key], want[stream][key], err_msg=f"{stream}/{key}")


def test_process_shards_partition_the_stream(hand_dataset):
    config = _config([hand_dataset], htl_probability=0.5)
    whole = P.navigation_dataset(config, shard=(0, 1))
    shards = [P.navigation_dataset(config, shard=(i, 2), block=2) for i in range(2)]
    # blocks of 2: global samples 0 1 | 2 3 | 4 5 | 6 7 ... go to shards 0 | 1 | 0 | 1 ...
    for i in range(8):
        got, want = shards[(i // 2) % 2][(i // 4) * 2 + i % 2], whole[i]
        for key in want:
            np.testing.assert_array_equal(got[key], want[key], err_msg=key)
    batches = [next(iter(P.make_pipeline(config, shard=(p, 2)))) for p in range(2)]
    one = next(iter(P.make_pipeline(config, shard=(0, 1))))
    assert batches[1]["images"].shape[0] == 2      # half of the global batch of 4
    for key in one:                                # side by side: the one-process batch, row for row
        np.testing.assert_array_equal(np.concatenate([b[key] for b in batches]), one[key], err_msg=key)
    with pytest.raises(ValueError, match="batch_size: global batch 4 is not divisible by 3"):
        P.make_pipeline(config, shard=(0, 3))


def test_each_epoch_draws_new_routes(hand_dataset):
    ds = P.navigation_dataset(_config([hand_dataset], shuffle=False, htl_probability=1.0, htl_routes=4))
    # Index i + 40 k is the same step (40 steps per epoch, unshuffled) in epoch k: the same frames,
    # one of the episode's 4 lifted routes drawn afresh each epoch.
    samples = [ds[3 + 40 * k] for k in range(12)]
    for s in samples[1:]:
        np.testing.assert_array_equal(s["images"], samples[0]["images"])
    distinct = {s["roadbook"].tobytes() for s in samples}
    assert 2 <= len(distinct) <= 4


def test_mixture_weights(tmp_path, hand):
    a = hand.write(tmp_path / "a", episodes=1, tag=1)
    b = hand.write(tmp_path / "b", episodes=1, tag=2)
    config = _config([a, b], datasets=((a, 3.0), (b, 1.0)), batch_size=8, htl_probability=0.0)
    it = iter(P.make_pipeline(config))
    tags = np.concatenate([next(it)["images"][:, -1, 0, 0, 0, 2] // 7 for _ in range(4)])
    assert np.sum(tags == 1) == 24 and np.sum(tags == 2) == 8


def test_skip_bad_and_errors(hand_dataset):
    ds = E.open_dataset(hand_dataset)
    path = ds.shard_file(0)
    with open(path, "r+b") as f:                          # clobber the middle of episode 0's shard
        f.seek(len(ds.read_raw(0, [0])[0]) * 8)
        f.write(b"\xff" * 4000)
    strict, errors = _sampler(hand_dataset, htl_probability=0.0), []
    for i in range(20):
        try:
            strict.sample(i, np.random.default_rng(0))
        except E.DatasetError as err:
            errors.append(err)
    assert errors and all(err.path == path and err.index is not None for err in errors)
    sampler = _sampler(hand_dataset, skip_bad=True, htl_probability=0.0)
    outputs = [sampler.sample(i, np.random.default_rng(0)) for i in range(40)]
    assert sampler.skipped > 0 and outputs.count(None) == sampler.skipped
    assert all(o is not None for o in outputs[20:])       # episode 1 is intact
    with pytest.raises(ValueError, match="num_waypoints: dataset .* stores 4, config wants 8"):
        P.NavigationSampler(ds, _config([hand_dataset], num_waypoints=8), Tokenizer.default())
    with pytest.raises(ValueError, match="mode: expected one of"):
        _config([hand_dataset], mode="ppo")
    with pytest.raises(ValueError, match="datasets: expected at least one"):
        P.PipelineConfig()
    with pytest.raises(ValueError, match=r"datasets: expected \(directory, weight\) pairs"):
        P.PipelineConfig(datasets=("some/dir",))
    spec = {**_config([hand_dataset]).inputs.to_dict(), "image_size": [16, 16]}
    reloaded = P.PipelineConfig(inputs=spec, datasets=[[hand_dataset, 2]])   # lists, as from JSON
    assert reloaded.datasets == ((hand_dataset, 2.0),) and reloaded.inputs.image_size == (16, 16)
    with pytest.raises(ValueError, match="inputs: expected the policy's InputSpec"):
        P.PipelineConfig(datasets=((hand_dataset, 1.0),))


def test_sft_pipeline_with_videoqa(hand_dataset, tmp_path):
    frames = np.full((5, 8, 8, 3), 9, np.uint8)
    examples = [videoqa.VideoQAExample(frames, np.linspace(-2, 0, 5).astype(np.float32),
                                       "Is the agent on a crosswalk?", a, "crosswalk", str(i))
                for i, a in enumerate(["yes", "no"] * 4)]
    videoqa.write_videoqa(str(tmp_path / "qa"), examples, source="sim")
    config = _config([hand_dataset], videoqa_datasets=((str(tmp_path / "qa"), 1.0),), videoqa_batch_size=2,
                     videoqa_max_tokens=32)
    batch = next(iter(P.make_pipeline(config)))
    assert set(batch) == {"navigation", "videoqa"} and batch["navigation"]["images"].shape[0] == 4
    qa = batch["videoqa"]
    assert qa["images"].shape == (2, 3, 1, 16, 16, 3) and qa["loss_mask"].shape == (2, 32)
    # 5 frames subsampled to 3 (first, middle, last), all valid.
    np.testing.assert_allclose(qa["frame_time"][0], [-2.0, -1.0, 0.0])
    tok = Tokenizer.default()
    for row in range(2):
        answer = qa["tokens"][row][qa["loss_mask"][row]].tolist()
        assert answer[-1] == tok.eos_id and tok.decode(answer[:-1]).strip() in ("yes", "no")
        prompt = qa["tokens"][row][qa["token_mask"][row] & ~qa["loss_mask"][row]].tolist()
        assert tok.decode(prompt) == "Question: Is the agent on a crosswalk?\nAnswer:"


def test_chatml_wraps_instructions_and_videoqa_turns_with_the_runs_tokenizer(hand_dataset, tmp_path):
    import os

    path = os.path.join(os.path.dirname(__file__), os.pardir, "fixtures", "pretrained_tiny", "qwen2", "tokenizer.json")
    tok = Tokenizer.from_file(path)
    frames = np.full((3, 8, 8, 3), 9, np.uint8)
    examples = [videoqa.VideoQAExample(frames, np.linspace(-1, 0, 3).astype(np.float32), "Is a car ahead?", a, "c",
                                       str(i)) for i, a in enumerate(["yes", "no"] * 2)]
    videoqa.write_videoqa(str(tmp_path / "qa"), examples, source="sim")
    config = _config([hand_dataset], videoqa_datasets=((str(tmp_path / "qa"), 1.0),), videoqa_batch_size=2,
                     videoqa_max_tokens=32, max_tokens=256, chat_format="chatml", tokenizer_json=tok.to_json())
    batch = next(iter(P.make_pipeline(config)))
    nav = batch["navigation"]
    text = tok.decode(nav["tokens"][0][nav["token_mask"][0]].tolist(), skip_special_tokens=False)
    assert text.startswith("Route: (") and text.endswith(" meters ahead.<|im_end|>\n<|im_start|>assistant\n")
    qa = batch["videoqa"]
    for row in range(2):
        prompt = qa["tokens"][row][qa["token_mask"][row] & ~qa["loss_mask"][row]].tolist()
        assert tok.decode(prompt, skip_special_tokens=False) == "Is a car ahead?<|im_end|>\n<|im_start|>assistant\n"
        answer = qa["tokens"][row][qa["loss_mask"][row]].tolist()
        assert tok.decode(answer, skip_special_tokens=False) in ("yes<|im_end|>", "no<|im_end|>")


def test_batches_fit_the_small_model(hand_dataset, tmp_path):
    from urbanvla_jax.models import presets, urbanvla

    model = presets.small()
    config = _config([hand_dataset], mode="iql", num_frames=model.max_frames, image_size=model.image_size,
                     num_cameras=model.num_cameras, batch_size=2)
    batch = next(iter(P.make_pipeline(config)))
    urbanvla.validate_inputs(model, **{k: batch[k] for k in urbanvla.INPUT_KEYS})
    urbanvla.validate_inputs(model, **{k: batch["next_" + k] for k in urbanvla.INPUT_KEYS})
    examples = [videoqa.VideoQAExample(np.zeros((2, 8, 8, 3), np.uint8), np.array([-0.5, 0.0], np.float32),
                                       "Which side is the road on?", "left", "road_side", "0")]
    videoqa.write_videoqa(str(tmp_path / "qa"), examples, source="sim")
    qa = next(iter(P.make_pipeline(dataclasses.replace(
        config, datasets=(), videoqa_datasets=((str(tmp_path / "qa"), 1.0),), mode="sft"))))
    urbanvla.validate_inputs(model, **{k: qa[k] for k in urbanvla.INPUT_KEYS})
