"""Simulator collection: a tiny dataset, physics-consistent records, determinism and resume."""
import os
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from urbanvla_jax.data import collect as C
from urbanvla_jax.data import episodes as E
from urbanvla_jax.sim import env as env_lib
from urbanvla_jax.sim import expert as expert_lib
from urbanvla_jax.sim import route_follower
from urbanvla_jax.sim import scene as scene_lib

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "sim"))
from test_env import CONFIG, hand_world  # noqa: E402  (the env tests' flat sidewalk world)


def _config(out, **kw):
    base = dict(task="pointnav", split="train", episodes=3, out=str(out), batch_size=2, image_size=16,
                max_steps=4, seed=5, render=False)   # the renderer's compile time is the sim tests' business
    base.update(kw)
    return C.CollectConfig(**base)


def _ego(p, origin):
    c, s = np.cos(origin[2]), np.sin(origin[2])
    d = p[:2] - origin[:2]
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])


def test_collect_resume_and_determinism(tmp_path):
    manifest = C.collect(_config(tmp_path / "a"), progress=False)
    assert manifest["num_episodes"] == 3 and manifest["num_steps"] == 12 and manifest["task"] == "pointnav"
    assert [c["name"] for c in manifest["cameras"]] == ["front", "left", "right", "rear"]
    assert E.validate(str(tmp_path / "a")).ok
    ds = E.open_dataset(str(tmp_path / "a"))
    steps = list(ds.iter_episode(1))
    assert steps[0].images.shape == (4, 16, 16, 3) and steps[0].images.dtype == np.uint8
    assert not any(s.done for s in steps)                  # cut by max_steps, not terminated
    assert ds.episodes[1]["meta"]["truncated"]
    for t, (a, b) in enumerate(zip(steps, steps[1:])):
        # The agent ends each decision at waypoint 1 of the executed timed trajectory (<= 1.5 m),
        # and the label's waypoint i is the recorded pose i decisions on.
        np.testing.assert_allclose(_ego(b.pose, a.pose), a.action[0, :2], atol=1e-4)
        for i, later in enumerate(steps[t + 1:]):
            np.testing.assert_allclose(a.expert_trajectory[i, :2], _ego(later.pose, a.pose), atol=1e-4)
        assert b.time_s - a.time_s == 0.5
        assert a.scene.shape == (scene_lib.NUM_FEATURES,)
    assert 0 < np.linalg.norm(steps[0].action[0, :2]) <= 1.5 + 1e-5
    ref = ds.route(E.route_id(1, "reference"))
    assert np.linalg.norm(ref[0] - steps[0].pose[:2]) < 3.0                           # route starts at the agent

    # Interrupt: episode 2 lost and the manifest never written; rerun resumes and reproduces it.
    shard = ds.shard_file(2)
    before = {ep: ds.read_raw(ep, range(4)) for ep in range(3)}
    os.remove(shard)
    os.remove(str(tmp_path / "a" / "manifest.json"))
    stamp = os.path.getmtime(ds.shard_file(0))
    with pytest.raises(E.DatasetError, match="manifest is missing"):
        E.open_dataset(str(tmp_path / "a"))
    C.collect(_config(tmp_path / "a"), progress=False)
    again = E.open_dataset(str(tmp_path / "a"))
    assert again.num_episodes == 3 and os.path.getmtime(again.shard_file(0)) == stamp   # not rewritten
    for ep in range(3):
        assert again.read_raw(ep, range(4)) == before[ep]


def test_noisy_expert_perturbs_actions(tmp_path):
    C.collect(_config(tmp_path / "n", episodes=2, policy="noisy_expert", perturb_prob=1.0), progress=False)
    ds = E.open_dataset(str(tmp_path / "n"))
    steps = list(ds.iter_episode(0))
    assert all(not np.allclose(s.action, s.expert_trajectory) for s in steps)
    for a, b in zip(steps, steps[1:]):          # the perturbed trajectory is what was executed
        if np.linalg.norm(a.action[0, :2]) <= 1.5:
            np.testing.assert_allclose(_ego(b.pose, a.pose), a.action[0, :2], atol=0.05)


def test_next_drifting_by_hand():
    config = C.CollectConfig(out="x", policy="drifting_expert", drift_prob=0.5, drift_steps=4.0, drift_max_m=3.0)
    # u = rng.random(4) with seed 0: 0.637, 0.270, 0.041, 0.017. A drift stops when u < 1/4 or at
    # 3 m from the route; an expert stretch starts a drift when u < 0.5.
    u = np.random.default_rng(0).random(4)
    drifting = np.array([True, True, True, False])
    lateral = np.array([1.0, 3.2, 1.0, 1.0])
    got = expert_lib.next_drifting(drifting, lateral, np.random.default_rng(0), prob=config.drift_prob,
                                   mean_steps=config.drift_steps, max_m=config.drift_max_m)
    assert u[0] >= 0.25 and u[2] < 0.25 and u[3] < 0.5
    np.testing.assert_array_equal(got, [True, False, False, True])


def test_drifting_expert_hands_the_wheel_to_the_route_follower(tmp_path):
    cfg = _config(tmp_path / "d", episodes=2, policy="drifting_expert", max_steps=12, drift_prob=1.0,
                  drift_steps=1e9, drift_max_m=50.0, route_noise="app")
    C.collect(cfg, progress=False)
    ds = E.open_dataset(str(tmp_path / "d"))
    for e in range(2):
        steps = list(ds.iter_episode(e))
        nav = ds.route(steps[0].nav_route_id)
        # From the second decision on the blind follower drives (drift_prob 1, drifts never end):
        # what it drove in each decision is pure pursuit of the nav-app route, the label the expert's way on.
        for step, after in zip(steps[1:], steps[2:]):
            want = np.asarray(route_follower.route_follower_trajectory(
                step.gnss_pose, np.asarray(nav, np.float32), len(nav)))
            np.testing.assert_allclose(step.action[0], want[0], atol=1e-4)
            np.testing.assert_allclose(_ego(after.pose, step.pose), want[0, :2], atol=1e-4)
        assert any(not np.allclose(s.action, s.expert_trajectory, atol=1e-3) for s in steps[1:])


def test_bad_arguments():
    with pytest.raises(ValueError, match="policy: expected one of"):
        C.CollectConfig(out="x", policy="random")
    with pytest.raises(ValueError, match="out: expected an output directory"):
        C.CollectConfig()
    with pytest.raises(ValueError, match="drift_prob: expected in"):
        C.CollectConfig(out="x", drift_prob=1.5)


def test_sim_videoqa_from_rollouts(tmp_path):
    from urbanvla_jax.data import videoqa

    config = _config(tmp_path / "q", episodes=2, max_steps=8)
    examples = videoqa.generate_sim_videoqa(config, num_frames=4, every=2, balanced=False)
    # Questions at steps 3, 5, 7 of each 8-step episode; every category but the road side always
    # has an answer (the road side only when a road is within 12 m).
    clips = {e.id.rsplit("/", 1)[0] for e in examples}
    assert clips == {f"{ep:06d}/{t}" for ep in range(2) for t in (3, 5, 7)}
    per_clip = {c: sorted(e.category for e in examples if e.id.startswith(c + "/")) for c in clips}
    assert all({"crosswalk", "obstacle", "pedestrians", "sidewalk_turn"} <= set(v) for v in per_clip.values())
    first = examples[0]
    assert first.frames.shape == (4, 16, 16, 3)
    np.testing.assert_allclose(first.frame_time, [-1.5, -1.0, -0.5, 0.0])
    # PointNav has no pedestrians.
    assert {e.answer for e in examples if e.category == "pedestrians"} == {"none"}
    dist = videoqa.answer_distribution(videoqa.balance(examples, np.random.default_rng(0)))
    assert "pedestrians" not in dist and all(len(set(v.values())) == 1 for v in dist.values())


def test_cached_reuses_a_complete_dataset(tmp_path):
    config = _config("unused", episodes=1, max_steps=2)
    root = C.cached(config, str(tmp_path), progress=False)
    assert (os.path.basename(root) == C.cache_key(config)
            and C.cache_key(config).startswith("pointnav_train_expert_1ep_"))
    stamp = os.path.getmtime(os.path.join(root, "manifest.json"))
    assert C.cached(config, str(tmp_path), progress=False) == root
    assert os.path.getmtime(os.path.join(root, "manifest.json")) == stamp      # not collected again
    assert C.cache_key(config) != C.cache_key(_config("unused", episodes=1, max_steps=3))
    assert C.cache_key(config) == C.cache_key(_config("elsewhere", episodes=1, max_steps=2, workers=2))


def test_cache_key_changes_with_the_simulator_version(monkeypatch):
    config = _config("unused", episodes=1, max_steps=2)
    before = C.cache_key(config)
    monkeypatch.setattr(C.env_lib, "SIM_VERSION", C.env_lib.SIM_VERSION + 1)
    assert C.cache_key(config) != before


def test_cached_sim_videoqa(tmp_path):
    from urbanvla_jax.data import videoqa

    config = _config("unused", episodes=2, max_steps=6)
    root = videoqa.cached_sim_videoqa(config, str(tmp_path), num_frames=2, every=1)
    ds = videoqa.VideoQADataset(root)
    dist = ds.manifest["answer_distribution"]
    assert all(len(set(counts.values())) == 1 for counts in dist.values())          # balanced
    assert len(ds) == sum(sum(c.values()) for c in dist.values())
    stamp = os.path.getmtime(os.path.join(root, "manifest.json"))
    assert videoqa.cached_sim_videoqa(config, str(tmp_path), num_frames=2, every=1) == root
    assert os.path.getmtime(os.path.join(root, "manifest.json")) == stamp


def test_collecting_into_a_dataset_of_other_settings_is_refused_and_it_stays_intact(tmp_path):
    C.collect(_config(tmp_path / "a", episodes=2), progress=False)
    before = {p: p.read_bytes() for p in (tmp_path / "a").rglob("*") if p.is_file()}
    with pytest.raises(ValueError, match=r"holds a collection with other settings \(task: stored 'pointnav', "
                                         r"now 'socialnav'\); use a new --out, or --overwrite"):
        C.collect(_config(tmp_path / "a", episodes=2, task="socialnav"), progress=False)
    assert {p: p.read_bytes() for p in (tmp_path / "a").rglob("*") if p.is_file()} == before
    # More episodes of the same settings extend it; --overwrite replaces it.
    assert C.collect(_config(tmp_path / "a", episodes=3), progress=False)["num_episodes"] == 3
    manifest = C.collect(_config(tmp_path / "a", episodes=2, task="socialnav"), progress=False, overwrite=True)
    assert manifest["task"] == "socialnav" and manifest["num_episodes"] == 2


def test_collecting_into_a_foreign_folder_is_refused(tmp_path):
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "thesis.tex").write_text("keep me")
    with pytest.raises(ValueError, match="is not empty and holds no collection of this project"):
        C.collect(_config(tmp_path / "notes"), progress=False)
    assert (tmp_path / "notes" / "thesis.tex").read_text() == "keep me"


def test_timed_labels_by_hand():
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 1.0, np.pi / 2], [2.0, 2.0, np.pi / 2]])
    branch = np.array([[0.0, -1.0, -np.pi / 2], [0.0, -2.0, -np.pi / 2]])
    labels = C.timed_labels(poses, {1: branch}, 2)
    # Step 0: the recorded poses 1 and 2 decisions on; step 2: pose 3, then held (the episode ended).
    np.testing.assert_allclose(labels[0], [[1.0, 0.0, 0.0], [2.0, 1.0, np.pi / 2]], atol=1e-6)
    np.testing.assert_allclose(labels[2], [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]], atol=1e-6)
    # Step 1 has a branch: world (0, -1) seen from (1, 0) facing +x is 1 m behind, 1 m right.
    np.testing.assert_allclose(labels[1], [[-1.0, -1.0, -np.pi / 2], [-1.0, -2.0, -np.pi / 2]], atol=1e-6)


def test_the_label_of_a_robot_2_m_off_a_straight_walkway_converges_to_its_centreline():
    route = np.stack([np.linspace(5.0, 75.0, 50), np.full(50, 20.0)], -1)
    params = jax.device_put(env_lib.make_task_params(CONFIG, hand_world(), np.array([5.0, 22.0, 0.0]),
                                                     np.array([75.0, 20.0]), route, 0))
    state, _ = env_lib.reset(params, jax.random.key(0))
    future = np.asarray(expert_lib.continuation(params, state))
    label = C.timed_labels(np.concatenate([np.asarray(state.pose)[None], future]), {}, 8)[0]
    lateral = label[:, 1]                          # the centreline is 2 m to the right (y = -2)
    assert np.all(np.diff(lateral) <= 1e-4) and lateral[0] > -1.0
    np.testing.assert_allclose(lateral[-4:], -2.0, atol=0.1)
    np.testing.assert_allclose(label[-1, 2], 0.0, atol=0.05)     # heading along the walkway again
    assert 8.0 < label[-1, 0] < 12.5                               # and on its way, at most 1.5 m a decision


def test_the_branch_of_a_clean_expert_episode_equals_its_recorded_future(monkeypatch):
    for task in ("pointnav", "socialnav"):
        config = _config("unused", task=task, episodes=2, max_steps=14)
        recorded = C.rollout_group(config, [0, 1])
        monkeypatch.setattr(C, "branches_needed", lambda *_: True)
        branched = C.rollout_group(config, [0, 1])
        monkeypatch.undo()
        for a, b in zip(recorded, branched):
            for s, t in zip(a["steps"], b["steps"]):
                np.testing.assert_allclose(s.expert_trajectory, t.expert_trajectory, atol=1e-5)
