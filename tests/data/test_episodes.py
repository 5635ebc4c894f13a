"""Episode format: round trip, atomic commit, validation errors naming file and index."""
import json
import os
import stat

import numpy as np
import pytest

from urbanvla_jax.data import episodes as E

CAMS = tuple(E.CameraInfo(n, a, 16, 24, 90.0) for n, a in (("front", 0.0), ("left", np.pi / 2)))


def _info(codec="png"):
    return E.DatasetInfo(source="sim", split="train", cameras=CAMS, num_waypoints=4, image_codec=codec,
                         decision_dt_s=0.5)


def _steps(ep, n, rng):
    out = []
    for t in range(n):
        out.append(E.StepRecord(
            images=rng.integers(0, 256, (2, 16, 24, 3), dtype=np.uint8),
            pose=np.array([t * 1.0, ep, 0.1 * t], np.float32),
            gnss_pose=np.array([t * 1.0 + 0.2, ep, 0.1 * t], np.float32),
            reference_route_id=E.route_id(ep, "reference"), nav_route_id=E.route_id(ep, "nav"),
            action=np.full((4, 3), t, np.float32), expert_trajectory=np.full((4, 3), -t, np.float32),
            reward_terms=E.RewardTerms(0.01 * t, t == 1, False), done=t == n - 1, time_s=0.5 * t))
    return out


def _routes(ep):
    return {E.route_id(ep, "reference"): [[0, 0], [10, 0]], E.route_id(ep, "nav"): [[0, 1], [10, 1.5]]}


def _write(root, lengths=(3, 5), codec="png"):
    rng = np.random.default_rng(0)
    w = E.DatasetWriter(root, _info(codec))
    written = {}
    for ep, n in enumerate(lengths):
        written[ep] = _steps(ep, n, rng)
        w.write_episode(ep, written[ep], _routes(ep), meta={"seed": ep})
    w.finalize(expected_episodes=len(lengths))
    return written


@pytest.mark.parametrize("codec", ["png", "raw"])
def test_round_trip_lossless(tmp_path, codec):
    written = _write(tmp_path, codec=codec)
    ds = E.open_dataset(tmp_path)
    assert ds.num_episodes == 2 and [ds.episode_length(i) for i in range(2)] == [3, 5]
    assert ds.manifest["num_steps"] == 8 and ds.manifest["schema_version"] == E.SCHEMA_VERSION
    got = ds.read_steps(1, [0, 4])
    for g, w in zip(got, [written[1][0], written[1][4]]):
        np.testing.assert_array_equal(g.images, w.images)
        np.testing.assert_array_equal(g.pose, w.pose)
        np.testing.assert_array_equal(g.gnss_pose, w.gnss_pose)
        np.testing.assert_array_equal(g.expert_trajectory, w.expert_trajectory)
        assert g.reward_terms == w.reward_terms and g.done == w.done and g.time_s == w.time_s
    np.testing.assert_array_equal(ds.route(E.route_id(1, "nav")), np.array([[0, 1], [10, 1.5]], np.float32))
    cam = ds.manifest["cameras"][0]
    assert cam["fx"] == pytest.approx(12.0) and cam["cx"] == 12.0 and cam["cy"] == 8.0  # 24 px, 90° hfov
    assert E.validate(tmp_path).ok


def test_statistics_by_hand(tmp_path):
    _write(tmp_path)
    st = E.open_dataset(tmp_path).manifest["statistics"]
    # |expert_trajectory| is t at every entry for steps t in (0,1,2) and (0..4): the last waypoint's
    # (the scale the per-waypoint scales grow to) are those t, per dim.
    values = np.array([0, 1, 2, 0, 1, 2, 3, 4], float)
    assert st["trajectory_scale"] == pytest.approx([np.percentile(values, 99)] * 3)
    assert st["collision_rate"] == pytest.approx(2 / 8) and st["episode_length_mean"] == 4.0


def test_jpeg_is_close(tmp_path):
    img = np.zeros((1, 16, 24, 3), np.uint8)
    img[0, :, :12] = (200, 30, 40)
    data = E.encode_image(img[0], "jpeg")
    assert np.abs(E.decode_image(data).astype(int) - img[0]).mean() < 6


def test_incomplete_dataset_is_not_complete(tmp_path):
    w = E.DatasetWriter(tmp_path, _info())
    w.write_episode(0, _steps(0, 2, np.random.default_rng(0)), _routes(0))
    with pytest.raises(E.DatasetError, match="manifest is missing"):
        E.open_dataset(tmp_path)
    assert w.has_episode(0) and not w.has_episode(1)
    with pytest.raises(ValueError, match="missing \\[1\\]"):
        w.finalize(expected_episodes=2)
    # A crashed write leaves only temporary files, which are never taken for an episode.
    open(os.path.join(tmp_path, "shards", ".tmp-x.array_record"), "wb").write(b"partial")
    assert w.committed_episodes() == [0]


def test_corrupt_record_named_by_file_and_index(tmp_path):
    _write(tmp_path)
    ds = E.open_dataset(tmp_path)
    path = ds.shard_file(1)
    blob = bytearray(open(path, "rb").read())
    raw = ds.read_raw(1, [2])[0]
    # Flip a byte inside step 2's payload (found by content; group_size 1 stores records verbatim).
    at = bytes(blob).find(raw[100:140])
    assert at > 0
    blob[at + 5] ^= 0xFF
    open(path, "wb").write(bytes(blob))
    with pytest.raises(E.DatasetError) as err:
        E.validate(tmp_path)
    assert err.value.path == path and err.value.index == 2
    assert "hash mismatch" in err.value.problem or "checksum" in err.value.problem
    report = E.validate(tmp_path, skip_bad=True)
    assert report.num_records == 8 and report.bad == [(path, 2, err.value.problem)]


def test_missing_shard_and_count_mismatch(tmp_path):
    _write(tmp_path)
    ds = E.open_dataset(tmp_path)
    manifest = json.load(open(tmp_path / "manifest.json"))
    manifest["episodes"][0]["stop"] = 7
    E.atomic_write_json(str(tmp_path / "manifest.json"), manifest)
    with pytest.raises(E.DatasetError, match="holds 3 records, manifest expects records \\[0, 7\\)"):
        E.validate(tmp_path)
    os.remove(ds.shard_file(1))
    report = E.validate(tmp_path, skip_bad=True)
    assert [(p, i) for p, i, _ in report.bad] == [(ds.shard_file(0), None), (ds.shard_file(1), None)]
    assert "missing" in report.bad[1][2]


def test_schema_and_bad_input(tmp_path):
    _write(tmp_path)
    manifest = json.load(open(tmp_path / "manifest.json"))
    manifest["schema_version"] = 99
    E.atomic_write_json(str(tmp_path / "manifest.json"), manifest)
    with pytest.raises(E.DatasetError, match="schema_version: expected 2, got 99"):
        E.open_dataset(tmp_path)
    w = E.DatasetWriter(tmp_path / "b", _info())
    steps = _steps(0, 2, np.random.default_rng(0))
    with pytest.raises(ValueError, match="route id '000000/nav' not among"):
        w.write_episode(0, steps, {E.route_id(0, "reference"): [[0, 0], [1, 0]]})
    with pytest.raises(ValueError, match="non-finite"):
        w.write_episode(0, steps, {**_routes(0), E.route_id(0, "nav"): [[0, 0], [np.nan, 0]]})
    with pytest.raises(ValueError, match="image_codec"):
        _info("gif")


def test_no_pickle_object_arrays():
    with pytest.raises(TypeError, match="numeric"):
        E.pack({"x": np.array(["a"], dtype=object)})
    good = E.pack({"x": np.arange(3, dtype=np.int16)})
    np.testing.assert_array_equal(E.unpack(good)["x"], [0, 1, 2])
    corrupt = bytearray(good)
    corrupt[-1] ^= 1
    with pytest.raises(ValueError, match="checksum mismatch"):
        E.unpack(bytes(corrupt))


def test_validate_cli(tmp_path, capsys):
    _write(tmp_path / "ok")
    assert E.main([str(tmp_path / "ok")]) == 0
    assert capsys.readouterr().out.strip() == "2 episodes, 8 records, 0 bad"
    assert E.main([str(tmp_path / "missing")]) == 1
    assert "manifest is missing" in capsys.readouterr().out


def test_dataset_files_take_the_mode_the_umask_gives(tmp_path):
    previous = os.umask(0o022)
    try:
        E.atomic_write_json(str(tmp_path / "shared.json"), {"a": 1})
        E.atomic_write_records(str(tmp_path / "shared.array_record"), iter([b"x"]))
        os.umask(0o077)
        E.atomic_write_json(str(tmp_path / "private.json"), {"a": 1})
    finally:
        os.umask(previous)
    mode = lambda name: stat.S_IMODE((tmp_path / name).stat().st_mode)  # noqa: E731
    assert mode("shared.json") == 0o644 and mode("shared.array_record") == 0o644
    assert mode("private.json") == 0o600


def _flip_in_record(ds, episode, step):
    """Flips a byte inside a record's payload (found by content: random pixels stay verbatim)."""
    path = ds.shard_file(episode)
    blob = bytearray(open(path, "rb").read())
    at = bytes(blob).find(ds.read_raw(episode, [step])[0][100:140])
    assert at > 0
    blob[at + 5] ^= 0xFF
    open(path, "wb").write(bytes(blob))
    return path, bytes(blob)


def test_finalize_sets_aside_an_episode_that_fails_to_read_and_rebuilds_over_the_rest(tmp_path):
    written = _write(tmp_path)
    path, flipped = _flip_in_record(E.open_dataset(tmp_path), 1, 2)
    side = open(os.path.join(tmp_path, "shards", "episode_000001.json"), "rb").read()
    writer = E.DatasetWriter(str(tmp_path), _info())
    with pytest.raises(E.DatasetError) as err:                     # by default a damaged episode is raised
        writer.finalize()
    assert err.value.path == path and err.value.index == 2
    with pytest.warns(UserWarning, match=r"shards/episode_000001.array_record, shards/episode_000001.json set aside"):
        manifest = writer.finalize(set_aside_damaged=True)
    assert [e["index"] for e in manifest["episodes"]] == [0] and manifest["num_steps"] == 3
    assert manifest["statistics"]["episode_length_mean"] == 3.0 and writer.committed_episodes() == [0]
    aside = tmp_path / E.DAMAGED / "episode_000001"
    assert (aside / "episode_000001.array_record").read_bytes() == flipped
    assert (aside / "episode_000001.json").read_bytes() == side
    problem = json.loads((aside / E.PROBLEM).read_text())
    assert problem["moved_from"] == ["shards/episode_000001.array_record", "shards/episode_000001.json"]
    assert problem["problem"].startswith(f"{path}[2]: ") and manifest["damaged"] == [
        {"folder": "damaged/episode_000001", **problem}]
    assert E.validate(tmp_path).ok
    ds = E.open_dataset(tmp_path)
    assert set(ds.route_ids) == {E.route_id(0, "reference"), E.route_id(0, "nav"), E.route_id(0, E.DRIVEN)}
    np.testing.assert_array_equal(ds.read_steps(0, [2])[0].images, written[0][2].images)
    # Episode 1 again: its name in damaged/ is taken, the next one set aside goes beside it.
    writer.write_episode(1, _steps(1, 4, np.random.default_rng(1)), _routes(1))
    writer.finalize()
    _flip_in_record(E.open_dataset(tmp_path), 1, 1)
    with pytest.warns(UserWarning, match="set aside into .*episode_000001-2: "):
        manifest = writer.finalize(set_aside_damaged=True)
    assert [d["folder"] for d in manifest["damaged"]] == ["damaged/episode_000001", "damaged/episode_000001-2"]
    assert (aside / "episode_000001.array_record").read_bytes() == flipped


def test_a_partial_whose_extras_lines_do_not_name_their_step_is_recovered_in_line_order(tmp_path):
    writer = E.DatasetWriter(str(tmp_path), _info())
    stream = writer.stream(0, _routes(0), {"seed": 3})
    written = _steps(0, 3, np.random.default_rng(0))
    for t, step in enumerate(written):
        stream.append(step, {"t": t})
    assert [json.loads(line)["step"] for line in open(os.path.join(stream.folder, stream.EXTRAS))] == [0, 1, 2]
    with open(os.path.join(stream.folder, stream.EXTRAS), "w") as f:       # as an older writer wrote them
        f.write('{"t": 0}\n{"t": 1}\n{"t": 2}\n')
    assert writer.recover_partial() == [0] and not os.path.exists(stream.folder)
    writer.finalize()
    ds = E.open_dataset(tmp_path)
    meta = ds.episodes[0]["meta"]
    assert meta[E.STEP_EXTRAS] == [{"t": 0}, {"t": 1}, {"t": 2}] and meta["seed"] == 3 and meta["recovered"]
    assert meta["recovery"] == {"dropped_steps": [], "why": {}, "extras_missing": [], "cut_extras_lines": []}
    for got, want in zip(ds.iter_episode(0), written):
        np.testing.assert_array_equal(got.images, want.images)
        assert got.time_s == want.time_s and got.done == want.done
