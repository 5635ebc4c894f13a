"""Every command through its real entry point: a bad argument is exit status 2 and one line, a bad
file exit status 1 and one line naming it; never a traceback."""
import argparse
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pymap3d
import pytest

from urbanvla_jax import cli, deploy, evaluate, export, replay, serve
from urbanvla_jax.data import collect
from urbanvla_jax.serving import recording
from urbanvla_jax.serving.recording import Decision, Recorder
from urbanvla_jax.serving.sensors import Reading
from urbanvla_jax.train import __main__ as train

REPO = Path(__file__).resolve().parents[1]
ORIGIN = (48.1372, 11.5756, 520.0)


@pytest.fixture(scope="module")
def damaged_run(sft_run, tmp_path_factory):
    """A copy of the tiny run whose params file has one byte flipped since it was saved."""
    workdir = tmp_path_factory.mktemp("damaged") / "run"
    shutil.copytree(sft_run[0], workdir)
    (params,) = (workdir / "checkpoints" / "2" / "params" / "d").iterdir()
    data = bytearray(params.read_bytes())
    data[len(data) // 2] ^= 0xFF
    params.write_bytes(bytes(data))
    return workdir


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """A recorded drive of four decisions (two 6x10 cameras)."""
    root = tmp_path_factory.mktemp("drive") / "drive"
    info = recording.dataset_info(image_shapes=[(6, 10)] * 2, azimuths=[0.0, math.pi], hfov_deg=[120.0, 100.0],
                                  period_s=0.5, num_waypoints=8)
    recorder = Recorder(str(root), info)
    route = np.array([[0.0, 0.0], [0.0, 20.0]])
    recorder.begin(route)
    trajectory = np.stack([np.arange(1, 9) * 0.5, np.zeros(8), np.zeros(8)], 1).astype(np.float32)
    for t in range(4):
        capture = 100.0 + 0.5 * t
        reading = Reading(np.full((2, 6, 10, 3), 10 * t, np.uint8), np.array([capture, capture]),
                          np.array([0.0, 2.0 * t, math.pi / 2]), capture, route)
        recorder.add(reading, Decision(t, capture, trajectory, None, round_trip_ms=40.0))
    recorder.end(terminal=True, reason="finished")
    recorder.close()
    return root


def _gpx(path: Path) -> Path:
    """A 20 m route north of ``ORIGIN``."""
    points = "".join(f'<trkpt lat="{la:.8f}" lon="{lo:.8f}"/>'
                     for la, lo, _ in (pymap3d.enu2geodetic(0.0, float(n), 0.0, *ORIGIN) for n in range(0, 21, 4)))
    path.write_text(f'<?xml version="1.0"?><gpx version="1.1" creator="test" xmlns="http://www.topografix.com/GPX/1/1">'
                    f'<trk><trkseg>{points}</trkseg></trk></gpx>')
    return path


COMMANDS = {"train": train.main, "evaluate": evaluate.main, "export": export.main, "serve": serve.main,
            "deploy": deploy.main, "replay": replay.main, "collect": collect.main}
SERVER = ["--server", "ws://127.0.0.1:9"]


def _error_lines(err: str) -> list[str]:
    """The error lines of a command's stderr (not its log warnings nor argparse's usage)."""
    return [line for line in err.splitlines() if ": error: " in line]


# (command, argv, what the one line says)
BAD_ARGUMENTS = [
    ("train", ["--config", "configs/sft.py:tiny", "--dry-run", "--devices", "0"],
     "argument --devices: expected an integer >= 1, got '0'"),
    ("train", ["--config", "configs/sft.py:tiny", "--dry-run", "--accelerator", "h100", "--mfu", "nan"],
     "argument --mfu: expected a number in (0, 1], got 'nan'"),
    ("train", ["--config", "no_such_config.py"], "--config: no config file 'no_such_config.py'"),
    ("evaluate", ["--policy", "expert", "--gnss-noise", "nan"], "argument --gnss-noise: expected a finite number >= 0"),
    ("evaluate", ["--policy", "expert", "--batch", "-1"], "argument --batch: expected an integer >= 1, got '-1'"),
    ("evaluate", ["--policy", "oracle"], "--policy: expected one of"),
    ("evaluate", ["--policy", "expert", "--image-size", "1"], "--image-size: height and width must be >= 2"),
    ("export", ["--workdir", "run", "--out", "b", "--batch", "0"], "argument --batch: expected an integer >= 1"),
    ("export", ["--workdir", "run", "--out", "b", "--platforms", "gameboy"], "platforms: expected a non-empty list"),
    ("export", ["--config", "no_such_config.py", "--dry-run"], "--config: no config file 'no_such_config.py'"),
    ("serve", ["--policy", "expert"], "--policy: expected bundle:DIR or checkpoint:RUN"),
    ("deploy", [*SERVER, "--heading", "nan"], "--heading"),
    ("deploy", [*SERVER, "--robot", "boat"], "argument --robot: invalid choice: 'boat'"),
    ("replay", ["drive", "--policy", "oracle"], "--policy: expected bundle:DIR, checkpoint:RUN or remote:URL"),
    ("collect", ["--episodes", "0", "--out", "c"], "argument --episodes: expected an integer >= 1, got '0'"),
    ("collect", ["--episodes", "1", "--out", "c", "--gnss-noise", "inf"], "argument --gnss-noise: expected a finite"),
    ("collect", ["--episodes", "1", "--out", "c", "--policy", "oracle"], "--policy: expected one of"),
]


@pytest.mark.parametrize("command, argv, message", BAD_ARGUMENTS,
                         ids=[f"{c}-{i}" for i, (c, _, _) in enumerate(BAD_ARGUMENTS)])
def test_a_bad_argument_is_exit_status_2_and_one_line(command, argv, message, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(REPO)
    with pytest.raises(SystemExit) as exit_info:
        COMMANDS[command](argv)
    err = capsys.readouterr().err
    assert exit_info.value.code == 2
    assert "Traceback" not in err
    (line,) = _error_lines(err)
    assert message in line


def _bad_files(damaged_run: Path, drive: Path, tmp: Path) -> dict[str, tuple[list[str], Path]]:
    """command -> (argv, the file its one line names)."""
    bad_gpx = tmp / "bad.gpx"
    bad_gpx.write_text("<gpx><trk>")
    foreign = tmp / "foreign"
    foreign.mkdir()
    (foreign / "manifest.json").write_text("{not a collection")
    nmea = tmp / "walk.nmea"
    nmea.write_text("")
    camera = tmp / "missing.mp4"
    return {
        "train": (["--config", "configs/sft.py:tiny", "--workdir", str(damaged_run), "--no-progress",
                   "--config.batch_size=8"], damaged_run),                        # 8 test devices
        "evaluate": (["--policy", f"checkpoint:{damaged_run}", "--episodes", "1"], damaged_run),
        "export": (["--workdir", str(damaged_run), "--out", str(tmp / "bundle")], damaged_run),
        "serve": (["--policy", f"checkpoint:{damaged_run}"], damaged_run),
        "deploy": ([*SERVER, "--route", str(bad_gpx)], bad_gpx),
        "deploy-camera": ([*SERVER, "--robot", "cameras", "--dry-run", "--max-decisions", "1", "--cameras", str(camera),
                           "--gnss", str(nmea), "--route", str(_gpx(tmp / "route.gpx"))], camera),
        "replay": ([str(drive), "--policy", f"checkpoint:{damaged_run}"], damaged_run),
        "collect": (["--episodes", "1", "--out", str(foreign)], foreign),
    }


@pytest.mark.parametrize("case", ["train", "evaluate", "export", "serve", "deploy", "deploy-camera", "replay",
                                  "collect"])
def test_a_bad_file_is_exit_status_1_and_one_line_naming_it(case, damaged_run, drive, tmp_path, monkeypatch,
                                                            capsys):
    monkeypatch.chdir(REPO)
    if case == "train":                      # the damaged checkpoint is moved aside: train a copy of the run
        shutil.copytree(damaged_run, tmp_path / "run")
        damaged_run = tmp_path / "run"
    argv, named = _bad_files(damaged_run, drive, tmp_path)[case]
    assert COMMANDS[case.split("-")[0]](argv) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    (line,) = _error_lines(err)
    assert str(named.resolve()) in line or str(named) in line


def test_the_damaged_checkpoint_line_says_what_was_expected(damaged_run, tmp_path, capsys):
    assert export.main(["--workdir", str(damaged_run), "--out", str(tmp_path / "bundle")]) == 1
    (line,) = _error_lines(capsys.readouterr().err)
    assert line.startswith(f"python -m urbanvla_jax.export: error: workdir {damaged_run.resolve()}: checkpoint 2 is "
                           "damaged: ")
    assert "is altered since the checkpoint was saved" in line and "whose files match its digest" in line
    assert not (tmp_path / "bundle").exists()


def test_the_real_process_prints_one_line_and_no_traceback(damaged_run, tmp_path):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    env.pop(cli.TRACEBACK_ENV, None)
    run = subprocess.run([sys.executable, "-m", "urbanvla_jax.export", "--workdir", str(damaged_run),
                          "--out", str(tmp_path / "bundle")], cwd=REPO, env=env, capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 1, run.stderr[-3000:]
    assert "Traceback" not in run.stderr
    (line,) = _error_lines(run.stderr)
    assert str(damaged_run.resolve()) in line and "is damaged" in line


def test_the_traceback_variable_raises_the_error_again(tmp_path, monkeypatch):
    monkeypatch.setenv(cli.TRACEBACK_ENV, "1")
    (tmp_path / "bad.gpx").write_text("<gpx>")
    with pytest.raises(ValueError, match="not a GPX file"):
        deploy.main([*SERVER, "--route", str(tmp_path / "bad.gpx")])


def test_an_error_is_one_line_naming_the_file_and_what_was_expected():
    assert cli.error_line(FileNotFoundError(2, "No such file or directory", "/x/route.gpx")) == \
        "/x/route.gpx: No such file or directory (expected an existing path)"
    assert cli.error_line(IsADirectoryError(21, "Is a directory", "/x/out.json")) == \
        "/x/out.json: Is a directory (expected a file)"
    assert cli.error_line(KeyError("decision_dt_s")) == "missing field 'decision_dt_s'"
    assert cli.error_line(ValueError("first\n  second\n")) == "first; second"


@pytest.mark.parametrize("helper, good, bad", [
    (cli.finite_float, ["-1.5", "0"], ["nan", "inf", "-inf", "x"]),
    (cli.positive_float, ["0.1"], ["0", "-1", "nan", "inf"]),
    (cli.non_negative_float, ["0", "2"], ["-0.1", "nan", "inf"]),
    (cli.positive_fraction, ["1", "0.4"], ["0", "1.5", "nan"]),
    (cli.positive_int, ["1"], ["0", "-2", "1.5", "nan"]),
    (cli.non_negative_int, ["0"], ["-1", "x"]),
])
def test_number_types_refuse_nan_inf_and_out_of_range(helper, good, bad):
    assert [helper(text) for text in good] == [float(text) for text in good]
    for text in bad:
        with pytest.raises(argparse.ArgumentTypeError, match=f"expected .*, got '{text}'"):
            helper(text)


def test_the_cli_module_imports_no_jax():
    run = subprocess.run([sys.executable, "-c", "import sys, urbanvla_jax.cli; "
                          "print(sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'numpy')))"],
                         cwd=REPO, capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "[]"
