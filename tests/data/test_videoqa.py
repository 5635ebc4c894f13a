"""VideoQA: LongVU-layout loader on a video the test writes; storage round trip; bad input."""
import json

import cv2
import numpy as np
import pytest

from urbanvla_jax.data import episodes as E
from urbanvla_jax.data import video, videoqa


def write_counting_video(path, num_frames=20, fps=10.0, size=(48, 64)):
    """Frame i is a solid grey of level 10 * i, so a decoded frame tells its index."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (size[1], size[0]))
    assert writer.isOpened()
    for i in range(num_frames):
        writer.write(np.full((*size, 3), 10 * i, np.uint8))
    writer.release()


def test_read_at_fps_picks_the_right_frames(tmp_path):
    write_counting_video(tmp_path / "v.avi")
    assert video.video_info(str(tmp_path / "v.avi")) == (10.0, 20)
    frames, times = video.read_at_fps(str(tmp_path / "v.avi"), 2.0, size=(24, 32))
    # 20 frames at 10 fps span 1.9 s; sampling at 2 fps -> t = 0, 0.5, 1.0, 1.5 -> frames 0, 5, 10, 15.
    np.testing.assert_allclose(times, [0.0, 0.5, 1.0, 1.5], atol=1e-6)
    assert frames.shape == (4, 24, 32, 3) and frames.dtype == np.uint8
    np.testing.assert_allclose(frames.reshape(4, -1).mean(1), [0, 50, 100, 150], atol=3)
    _, capped = video.read_at_fps(str(tmp_path / "v.avi"), 10.0, max_frames=3)
    # 20 samples at 10 fps capped to 3: positions 0, 9.5, 19 of the 20, rounded half to even -> 0, 10, 19.
    np.testing.assert_allclose(capped, [0.0, 1.0, 1.9], atol=1e-6)


def test_longvu_loader_and_round_trip(tmp_path):
    write_counting_video(tmp_path / "a.avi")
    ann = [{"id": "clip-a", "video": "a.avi", "conversations": [
        {"from": "human", "value": "<image>\nIs the scene getting brighter?"}, {"from": "gpt", "value": "yes"},
        {"from": "human", "value": "How many frames?"}, {"from": "gpt", "value": "twenty"}]}]
    (tmp_path / "ann.json").write_text(json.dumps(ann))
    examples, skipped = videoqa.load_longvu(str(tmp_path / "ann.json"), str(tmp_path), fps=2.0,
                                            max_frames=8, image_size=(16, 16))
    assert skipped == 0 and [(e.question, e.answer) for e in examples] == [
        ("Is the scene getting brighter?", "yes"), ("How many frames?", "twenty")]
    np.testing.assert_allclose(examples[0].frame_time, [-1.5, -1.0, -0.5, 0.0], atol=1e-6)
    videoqa.write_videoqa(str(tmp_path / "ds"), examples, source="web")
    ds = videoqa.VideoQADataset(str(tmp_path / "ds"))
    assert len(ds) == 2 and ds.manifest["answer_distribution"] == {"": {"twenty": 1, "yes": 1}}
    back = ds[1]
    np.testing.assert_array_equal(back.frames, examples[1].frames)  # PNG is lossless
    assert back.answer == "twenty" and back.id == "clip-a/1"


def test_longvu_bad_entries(tmp_path):
    (tmp_path / "broken.mp4").write_bytes(b"not a video at all")
    ann = [{"id": "x", "video": "missing.avi", "conversations": [{"from": "human", "value": "q"},
                                                                 {"from": "gpt", "value": "a"}]},
           {"id": "y", "video": "broken.mp4", "conversations": [{"from": "human", "value": "q"},
                                                                {"from": "gpt", "value": "a"}]},
           {"id": "z", "video": "broken.mp4", "conversations": [{"from": "human", "value": "q"}]}]
    (tmp_path / "ann.json").write_text(json.dumps(ann))
    with pytest.raises(E.DatasetError, match=r"ann.json\[0\]: video .*missing.avi: video file is missing"):
        videoqa.load_longvu(str(tmp_path / "ann.json"), str(tmp_path))
    (tmp_path / "ann1.json").write_text(json.dumps(ann[1:]))
    with pytest.raises(E.DatasetError, match=r"ann1.json\[0\]: video .*broken.mp4: opencv cannot open"):
        videoqa.load_longvu(str(tmp_path / "ann1.json"), str(tmp_path))
    examples, skipped = videoqa.load_longvu(str(tmp_path / "ann.json"), str(tmp_path), skip_bad=True)
    assert examples == [] and skipped == 3


def _scene(**kw):
    """20 m x 20 m at 0.5 m cells: sidewalk everywhere, road for y < 2 m, a crosswalk at x in [10, 12)."""
    semantic = np.ones((40, 40), np.uint8)
    semantic[:4] = 0                          # rows i < 4 <-> y < 2 m: road
    semantic[4:10, 20:24] = 2                 # crosswalk x in [10, 12), y in [2, 5)
    base = dict(semantic=semantic, origin=np.zeros(2), resolution=0.5,
                object_xy=np.array([[14.0, 6.3], [8.5, 9.0]]), object_radius=np.array([0.3, 0.3]),
                object_valid=np.array([True, True]), pose=np.array([10.0, 6.0, 0.0]),
                ped_xy=np.array([[12.0, 5.0], [15.0, 8.5], [25.0, 6.0], [11.0, 6.0]]),
                ped_valid=np.array([True, True, True, False]),
                reference_route=np.array([[0.0, 6.0], [18.0, 6.0], [18.0, 20.0]]))
    base.update(kw)
    return videoqa.SceneState(**base)


def test_scene_questions_by_hand():
    scene = _scene()
    # Pedestrians at ego (2, -1) and (5, 2.5) count; (15, 0) is beyond 10 m; the 4th is invalid.
    assert videoqa.pedestrians_ahead(scene) == "two"
    assert videoqa.on_crosswalk(scene) == "no"              # (10, 6) is sidewalk (y >= 5)
    assert videoqa.on_crosswalk(_scene(pose=np.array([11.0, 3.0, 0.0]))) == "yes"
    assert videoqa.road_side(scene) == "right"              # road south of a pose facing east
    assert videoqa.road_side(_scene(pose=np.array([10.0, 6.0, np.pi]))) == "left"
    assert videoqa.road_side(_scene(semantic=np.ones((40, 40), np.uint8))) is None
    assert videoqa.obstacle_ahead(scene) == "yes"           # object at ego (4, 0.3)
    assert videoqa.obstacle_ahead(_scene(pose=np.array([10.0, 6.0, np.pi / 2]))) == "no"   # (8.5, 9) at ego (3, 1.5)
    assert videoqa.sidewalk_turn(scene) == "left"           # corner 8 m ahead, turning north
    assert videoqa.sidewalk_turn(_scene(pose=np.array([18.0, 10.0, np.pi / 2]))) == "straight"
    # The path (y = 6 east, then x = 18 north): on it, 2.5 m to its south facing east (path left),
    # facing west (path right), 1.5 m west of the north leg facing north (path right, 1.5 m).
    assert videoqa.path_side(scene) == "here"
    assert videoqa.path_side(_scene(pose=np.array([10.0, 3.5, 0.0]))) == "left"
    assert videoqa.path_side(_scene(pose=np.array([10.0, 3.5, np.pi]))) == "right"
    assert videoqa.path_side(_scene(pose=np.array([16.5, 12.0, np.pi / 2]))) == "right"
    assert videoqa.path_side(_scene(pose=np.array([16.5, 12.0, np.pi / 2])), free_m=2.0) == "here"
    categories = [c for c, _, _ in videoqa.scene_questions(_scene(semantic=np.ones((40, 40), np.uint8)))]
    assert categories == ["pedestrians", "crosswalk", "obstacle", "sidewalk_turn", "path_side"]   # no road


def test_balance_equalises_answers():
    frames, t = np.zeros((1, 2, 2, 3), np.uint8), np.zeros(1, np.float32)
    ex = ([videoqa.VideoQAExample(frames, t, "q", "yes", "a")] * 7
          + [videoqa.VideoQAExample(frames, t, "q", "no", "a")] * 3
          + [videoqa.VideoQAExample(frames, t, "q", "no", "b")] * 4)
    out = videoqa.balance(ex, np.random.default_rng(0))
    assert videoqa.answer_distribution(out) == {"a": {"no": 3, "yes": 3}}


def test_longvu_cli(tmp_path, capsys):
    write_counting_video(tmp_path / "a.avi")
    ann = [{"id": "a", "video": "a.avi", "conversations": [{"from": "human", "value": "<video>\nBright?"},
                                                          {"from": "gpt", "value": "no"}]}]
    (tmp_path / "ann.json").write_text(json.dumps(ann))
    videoqa.main(["--longvu", str(tmp_path / "ann.json"), "--out", str(tmp_path / "ds"), "--fps", "4",
                  "--image-size", "16"])
    assert json.loads(capsys.readouterr().out) == {"examples": 1, "answer_distribution": {"": {"no": 1}}}
    ds = videoqa.VideoQADataset(str(tmp_path / "ds"))
    assert ds[0].question == "Bright?" and ds[0].frames.shape == (8, 16, 16, 3)   # 1.9 s at 4 fps


def test_a_corrupt_record_is_found_before_training(tmp_path):
    frames = np.zeros((2, 8, 8, 3), np.uint8)
    examples = [videoqa.VideoQAExample(frames, np.array([-0.5, 0.0], np.float32), "Is it?", "yes", "c", f"id{i}")
                for i in range(3)]
    root = str(tmp_path / "vqa")
    videoqa.write_videoqa(root, examples, source="sim")
    assert videoqa.validate_videoqa(root) == 3
    records = [videoqa._encode(examples[0]), b"\x93garbage", videoqa._encode(examples[2])]
    E.atomic_write_records(f"{root}/{videoqa.EXAMPLES}", iter(records))
    with pytest.raises(E.DatasetError, match=r"examples.*\[1\]: bad example record"):
        videoqa.validate_videoqa(root)


def _tree(root):
    """{relative path: bytes} of every file under root."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _longvu_files(tmp_path, answer="no"):
    write_counting_video(tmp_path / "a.avi")
    ann = [{"id": "a", "video": "a.avi", "conversations": [{"from": "human", "value": "Bright?"},
                                                          {"from": "gpt", "value": answer}]}]
    (tmp_path / f"ann_{answer}.json").write_text(json.dumps(ann))
    return str(tmp_path / f"ann_{answer}.json")


def test_videoqa_out_refuses_a_navigation_dataset_and_foreign_files_and_replaces_only_when_told(
        tmp_path, capsys, hand):
    ann = _longvu_files(tmp_path)
    navigation = tmp_path / "nav"
    hand.write(navigation, episodes=1, steps=4)
    before = _tree(navigation)
    with pytest.raises(SystemExit):
        videoqa.main(["--longvu", ann, "--out", str(navigation), "--image-size", "16"])
    assert "holds a navigation dataset; use a new --out, or --overwrite" in capsys.readouterr().err
    assert _tree(navigation) == before
    assert E.validate(str(navigation)).num_episodes == 1

    foreign = tmp_path / "photos"
    foreign.mkdir()
    (foreign / "holiday.jpg").write_bytes(b"\xff\xd8 a photo")
    with pytest.raises(SystemExit):
        videoqa.main(["--longvu", ann, "--out", str(foreign)])
    assert "is not empty and holds no dataset of this project" in capsys.readouterr().err
    assert _tree(foreign) == {"holiday.jpg": b"\xff\xd8 a photo"}
    with pytest.raises(ValueError, match="out: .*photos is not empty"):
        videoqa.write_videoqa(str(foreign), [], source="web")
    assert _tree(foreign) == {"holiday.jpg": b"\xff\xd8 a photo"}

    out = tmp_path / "qa"
    videoqa.main(["--longvu", ann, "--out", str(out), "--image-size", "16"])
    capsys.readouterr()
    first = _tree(out)
    with pytest.raises(SystemExit):                      # another VideoQA dataset is refused too
        videoqa.main(["--longvu", _longvu_files(tmp_path, "yes"), "--out", str(out), "--image-size", "16"])
    assert "holds a VideoQA dataset" in capsys.readouterr().err
    assert _tree(out) == first
    videoqa.main(["--longvu", _longvu_files(tmp_path, "yes"), "--out", str(navigation), "--image-size", "16",
                  "--overwrite"])
    assert json.loads(capsys.readouterr().out)["answer_distribution"] == {"": {"yes": 1}}
    assert sorted(_tree(navigation)) == [videoqa.EXAMPLES, E.MANIFEST]       # replaced, nothing left over
    assert videoqa.VideoQADataset(str(navigation))[0].answer == "yes"
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []   # no staging folder


def test_a_videoqa_write_that_fails_leaves_the_old_dataset(tmp_path, monkeypatch):
    frames = np.zeros((1, 4, 4, 3), np.uint8)
    good = videoqa.VideoQAExample(frames, np.zeros(1, np.float32), "Is it?", "yes", "c", "a")
    root = tmp_path / "qa"
    videoqa.write_videoqa(str(root), [good], source="sim")
    before = _tree(root)
    bad = videoqa.VideoQAExample(np.zeros((1, 4, 4), np.uint8), np.zeros(1, np.float32), "Is it?", "no")
    with pytest.raises(ValueError, match=r"frames: expected \(T >= 1, H, W, 3\) uint8"):
        videoqa.write_videoqa(str(root), [good, bad], source="sim", overwrite=True)
    assert _tree(root) == before
    assert [p.name for p in tmp_path.iterdir()] == ["qa"]


@pytest.mark.parametrize("entry, problem", [
    ({"id": "s", "video": "a.avi", "conversations": "What is this? It is a street."},
     r"'conversations': expected a list of \{'from', 'value'\} turns, got str"),
    ({"id": "i", "video": "a.avi", "conversations": [1, 2]},
     r"'conversations'\[0\]: expected a \{'from', 'value'\} turn, got int"),
    ({"id": "v", "video": 7, "conversations": [{"from": "human", "value": "q"}, {"from": "gpt", "value": "a"}]},
     r"'video': expected a video path relative to .*, got 7"),
])
def test_malformed_longvu_entries_name_the_file_and_entry_and_are_skipped(tmp_path, entry, problem):
    write_counting_video(tmp_path / "a.avi")
    good = {"id": "g", "video": "a.avi", "conversations": [{"from": "human", "value": "Bright?"},
                                                           {"from": "gpt", "value": "no"}]}
    (tmp_path / "ann.json").write_text(json.dumps([good, entry]))
    with pytest.raises(E.DatasetError, match=r"ann.json\[1\]: " + problem) as raised:
        videoqa.load_longvu(str(tmp_path / "ann.json"), str(tmp_path), image_size=(8, 8))
    assert raised.value.index == 1 and raised.value.path.endswith("ann.json")
    examples, skipped = videoqa.load_longvu(str(tmp_path / "ann.json"), str(tmp_path), image_size=(8, 8),
                                            skip_bad=True)
    assert skipped == 1 and [(e.id, e.answer) for e in examples] == [("g/0", "no")]
