"""Exported bundles: the checkpoint policy's trajectories from jax + numpy + tokenizers alone."""
import json
import re
import shutil
import struct
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from tests.conftest import ObservedPolicy
from urbanvla_jax import export as export_cli
from urbanvla_jax.data.episodes import umask
from urbanvla_jax.policy import bundle as bundle_lib
from urbanvla_jax.policy import checkpoint as policy_checkpoint
from urbanvla_jax.policy import export, registry
from urbanvla_jax.sim import env as env_lib
from urbanvla_jax.sim import render as render_lib
from urbanvla_jax.sim import rollout as rollout_lib
from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import recipe


@pytest.fixture(scope="package")
def bundle_dir(sft_run, tmp_path_factory):
    workdir, _, _ = sft_run
    out = tmp_path_factory.mktemp("bundles") / "tiny"
    export_cli.main(["--workdir", str(workdir), "--out", str(out), "--batch", "2"])
    return out


def _drive(policy, observations):
    policy.reset(len(observations[0].images))
    return np.stack([policy(o) for o in observations])


def test_bundle_in_a_fresh_process_equals_the_checkpoint_policy_without_model_code(sft_run, bundle_dir,
                                                                                    observation, tmp_path):
    workdir, _, _ = sft_run
    # Three decisions, so that the camera history (T = 2 frames) matters.
    observations = [observation(2, seed=s) for s in range(3)]
    expected = _drive(policy_checkpoint.load_policy(workdir), observations)
    np.savez(tmp_path / "obs.npz", **{f"{k}_{i}": getattr(o, k) for i, o in enumerate(observations)
                                      for k in ("images", "gnss_pose", "nav_route", "nav_route_len")})
    script = textwrap.dedent(f"""
        import json, sys
        import numpy as np
        from urbanvla_jax.policy import load_bundle
        data = np.load({str(tmp_path / "obs.npz")!r})
        policy = load_bundle({str(bundle_dir)!r})
        policy.reset(2)
        out = [policy({{k: data[f"{{k}}_{{i}}"] for k in ("images", "gnss_pose", "nav_route", "nav_route_len")}})
               for i in range(3)]
        np.save({str(tmp_path / "out.npy")!r}, np.stack(out))
        heavy = sorted(m for m in sys.modules if m.split(".")[0] == "flax"
                       or m.startswith(("urbanvla_jax.models", "urbanvla_jax.train", "urbanvla_jax.data")))
        print(json.dumps(heavy))
    """)
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    assert json.loads(run.stdout.strip().splitlines()[-1]) == []
    np.testing.assert_allclose(np.load(tmp_path / "out.npy"), expected, atol=1e-5, rtol=0)


def test_bundle_describes_itself_and_reproduces_its_example(sft_run, bundle_dir):
    _, config, _ = sft_run
    policy = bundle_lib.load_bundle(bundle_dir)
    manifest = policy.manifest
    assert (manifest["batch_size"] == 2 and manifest["platforms"] == ["cpu"]
            and manifest["jax_version"] == jax.__version__)
    assert manifest["source"]["step"] == 2
    assert policy.spec == recipe.input_spec(config, recipe.model_config(config))
    assert manifest["output_shape"] == [2, recipe.model_config(config).num_waypoints, 3]
    example, trajectory = policy.example()
    policy.reset(2)
    np.testing.assert_allclose(policy(example), trajectory, atol=manifest["example_tolerance"])


def test_bundle_pads_a_smaller_batch_and_splits_a_larger_one(sft_run, bundle_dir, observation):
    workdir, _, _ = sft_run
    reference, exported = policy_checkpoint.load_policy(workdir), bundle_lib.load_bundle(bundle_dir)
    for batch in (1, 3):
        observations = [observation(batch, seed=s) for s in range(2)]
        np.testing.assert_allclose(_drive(exported, observations), _drive(reference, observations), atol=1e-5)


def _copy(bundle_dir, tmp_path):
    target = tmp_path / "copy"
    shutil.copytree(bundle_dir, target)
    return target


def test_bad_bundles_are_one_clear_error(bundle_dir, tmp_path):
    with pytest.raises(bundle_lib.BundleError, match="not a directory"):
        bundle_lib.load_bundle(tmp_path / "absent")
    with pytest.raises(bundle_lib.BundleError, match="not for 'tpu'"):
        bundle_lib.load_bundle(bundle_dir, platform="tpu")

    broken = _copy(bundle_dir, tmp_path)
    (broken / bundle_lib.TOKENIZER).unlink()
    with pytest.raises(bundle_lib.BundleError, match="missing file tokenizer.json"):
        bundle_lib.load_bundle(broken)

    altered = _copy(bundle_dir, tmp_path / "a")
    data = bytearray((altered / bundle_lib.PARAMS).read_bytes())
    data[-8] ^= 0xFF
    (altered / bundle_lib.PARAMS).write_bytes(bytes(data))
    with pytest.raises(bundle_lib.BundleError, match="params.safetensors does not match its sha256"):
        bundle_lib.load_bundle(altered)

    other_jax = _copy(bundle_dir, tmp_path / "j")
    _rewrite_manifest(other_jax, jax_version="0.4.1")
    with pytest.raises(bundle_lib.BundleError, match="exported with jax 0.4.1"):
        bundle_lib.load_bundle(other_jax)

    garbled = _copy(bundle_dir, tmp_path / "g")
    (garbled / bundle_lib.MANIFEST).write_text("{not json")
    with pytest.raises(bundle_lib.BundleError, match="bundle.json is not valid JSON"):
        bundle_lib.load_bundle(garbled)


def _write_sealed(bundle, manifest):
    """Writes ``manifest`` as bundle.json with the digest of its fields, as a forger who knows the
    format would (so that the checks behind the seal are reached)."""
    manifest = {k: v for k, v in manifest.items() if k != bundle_lib.MANIFEST_DIGEST}
    manifest[bundle_lib.MANIFEST_DIGEST] = bundle_lib.manifest_sha256(manifest)
    (bundle / bundle_lib.MANIFEST).write_text(json.dumps(manifest))


def _reseal(bundle, name):
    """Writes the sha256 of the (tampered) file ``name`` into bundle.json, and seals it."""
    manifest = json.loads((bundle / bundle_lib.MANIFEST).read_text())
    manifest["files"][name] = bundle_lib.sha256(bundle / name)
    _write_sealed(bundle, manifest)


def _rewrite_manifest(bundle, **fields):
    """bundle.json with ``fields`` replaced (None: removed), sealed."""
    manifest = json.loads((bundle / bundle_lib.MANIFEST).read_text())
    manifest.update(fields)
    _write_sealed(bundle, {k: v for k, v in manifest.items() if v is not None})


def _edit_inputs(bundle, edit):
    """bundle.json with its input spec passed through ``edit``, written as a hand edit would be:
    the digest left as it was."""
    manifest = json.loads((bundle / bundle_lib.MANIFEST).read_text())
    edit(manifest["inputs"])
    (bundle / bundle_lib.MANIFEST).write_text(json.dumps(manifest, indent=1))


def _swap_first_cameras(inputs):
    inputs["azimuths"][:2] = inputs["azimuths"][1::-1]


def _faster_decisions(inputs):
    inputs["decision_dt_s"] = 0.1


def _scaled_trajectories(inputs):
    inputs["trajectory_scale"] = [10 * x for x in inputs["trajectory_scale"]]


@pytest.mark.parametrize("edit", [_swap_first_cameras, _faster_decisions, _scaled_trajectories])
def test_a_hand_edited_manifest_is_refused_at_load(bundle_dir, tmp_path, edit):
    edited = _copy(bundle_dir, tmp_path)
    _edit_inputs(edited, edit)
    problem = rf"bundle {re.escape(str(edited.resolve()))}: bundle.json does not match its bundle_sha256: " \
              r"the manifest was changed after export"
    with pytest.raises(bundle_lib.BundleError, match=problem):
        bundle_lib.load_bundle(edited)


def test_an_untouched_or_reformatted_manifest_loads_and_names_its_digest(bundle_dir, tmp_path):
    intact = bundle_lib.load_bundle(bundle_dir)
    manifest = json.loads((bundle_dir / bundle_lib.MANIFEST).read_text())
    assert manifest[bundle_lib.MANIFEST_DIGEST] == bundle_lib.manifest_sha256(manifest)
    assert intact.source["sha256"] == intact.source["bundle_sha256"] == manifest[bundle_lib.MANIFEST_DIGEST]
    reformatted = _copy(bundle_dir, tmp_path)                 # other whitespace and key order: the same fields
    (reformatted / bundle_lib.MANIFEST).write_text(json.dumps(dict(reversed(manifest.items()))))
    assert bundle_lib.load_bundle(reformatted, check_example=False).source["sha256"] == intact.source["sha256"]


def test_an_unsealed_manifest_is_refused_with_what_to_do(bundle_dir, tmp_path):
    manifest = json.loads((bundle_dir / bundle_lib.MANIFEST).read_text())
    del manifest[bundle_lib.MANIFEST_DIGEST]
    stripped = _copy(bundle_dir, tmp_path / "s")
    (stripped / bundle_lib.MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(bundle_lib.BundleError, match="bundle.json has no bundle_sha256: the manifest was changed"):
        bundle_lib.load_bundle(stripped)
    old = _copy(bundle_dir, tmp_path / "o")                   # a bundle exported before manifests were sealed
    (old / bundle_lib.MANIFEST).write_text(json.dumps({**manifest, "format": "urbanvla_jax.bundle/1"}))
    with pytest.raises(bundle_lib.BundleError, match=rf"format 'urbanvla_jax.bundle/1' \(exported before bundle "
                                                     rf"manifests were sealed\); expected 'urbanvla_jax.bundle/2': "
                                                     rf"export it again, python -m urbanvla_jax.export --workdir "
                                                     rf"{re.escape(manifest['source']['workdir'])} --out NEW_DIR"):
        bundle_lib.load_bundle(old)


def test_params_of_another_shape_and_a_lying_header_are_errors_at_load(bundle_dir, tmp_path):
    shaped = _copy(bundle_dir, tmp_path / "s")
    flat = load_file(str(shaped / bundle_lib.PARAMS))
    key = "action_head/dense_0/bias"
    (width,) = flat[key].shape
    flat[key] = np.zeros((width // 2,), np.float32)
    save_file(flat, str(shaped / bundle_lib.PARAMS))
    _reseal(shaped, bundle_lib.PARAMS)
    with pytest.raises(bundle_lib.BundleError, match=rf"params.safetensors {key}: \({width // 2},\) float32, "
                                                     rf"the act was exported for \({width},\) float32"):
        bundle_lib.load_bundle(shaped, check_example=False)
    del flat[key]
    save_file(flat, str(shaped / bundle_lib.PARAMS))
    _reseal(shaped, bundle_lib.PARAMS)
    with pytest.raises(bundle_lib.BundleError, match=rf"does not hold the params .*: missing \['{key}'\]"):
        bundle_lib.load_bundle(shaped, check_example=False)

    huge = _copy(bundle_dir, tmp_path / "h")
    data = bytearray((huge / bundle_lib.PARAMS).read_bytes())
    data[:8] = struct.pack("<Q", 10**12)
    (huge / bundle_lib.PARAMS).write_bytes(bytes(data))
    _reseal(huge, bundle_lib.PARAMS)
    with pytest.raises(bundle_lib.BundleError, match=rf"params.safetensors: header claims 1000000000000 bytes, "
                                                     rf"the file has {len(data)}"):
        bundle_lib.load_bundle(huge, check_example=False)
    data[:8] = (bundle_dir / bundle_lib.PARAMS).read_bytes()[:8]
    data[8:16] = b"garbage!"
    (huge / bundle_lib.PARAMS).write_bytes(bytes(data))
    _reseal(huge, bundle_lib.PARAMS)
    with pytest.raises(bundle_lib.BundleError, match="params.safetensors is not a readable safetensors file"):
        bundle_lib.load_bundle(huge, check_example=False)


def test_manifest_fields_are_checked_at_load(bundle_dir, tmp_path):
    manifest = json.loads((bundle_dir / bundle_lib.MANIFEST).read_text())
    images = manifest["input_shapes"]["images"]
    cases = [({"input_shapes": None}, r"bundle.json input_shapes: missing"),
             ({"input_shapes": {**manifest["input_shapes"], "images": [[2, 2, 4, 32, 32, 3], "uint8"]}},
              rf"bundle.json input_shapes.images: \[\[2, 2, 4, 32, 32, 3\], 'uint8'\], expected "
              rf"\[\[{', '.join(map(str, images[0]))}\], 'uint8'\]"),
             ({"batch_size": "2"}, r"bundle.json batch_size: expected an integer >= 1, got '2'"),
             ({"output_shape": [2, 5, 3]}, r"bundle.json output_shape: \[2, 5, 3\], expected \[2, 8, 3\]"),
             ({"example_tolerance": None}, r"bundle.json example_tolerance: missing"),
             ({"files": ["act.cpu.jaxexport"]}, r"bundle.json files: expected a map")]
    for i, (fields, problem) in enumerate(cases):
        bundle = _copy(bundle_dir, tmp_path / str(i))
        _rewrite_manifest(bundle, **fields)
        with pytest.raises(bundle_lib.BundleError, match=problem):
            bundle_lib.load_bundle(bundle, check_example=False)


def test_swapped_params_are_refused_at_load_by_the_shipped_example(bundle_dir, tmp_path):
    swapped = _copy(bundle_dir, tmp_path)
    rng = np.random.default_rng(0)           # params of another run: same names, shapes and values, shuffled
    flat = {k: rng.permutation(v.reshape(-1)).reshape(v.shape)
            for k, v in load_file(str(swapped / bundle_lib.PARAMS)).items()}
    save_file(flat, str(swapped / bundle_lib.PARAMS))
    _reseal(swapped, bundle_lib.PARAMS)
    problem = (r"example.npz: the act gives trajectories up to .* from those recorded at export "
               r"\(tolerance 0.0001\): the params do not belong to the act")
    with pytest.raises(bundle_lib.BundleError, match=problem):
        bundle_lib.load_bundle(swapped)
    with pytest.raises(bundle_lib.BundleError, match=problem):
        registry.make_policy(f"bundle:{swapped}")
    unchecked = registry.make_policy(f"bundle:{swapped}", check_example=False)
    example, trajectory = unchecked.example()
    unchecked.reset(2)
    assert np.max(np.abs(unchecked(example) - trajectory)) > 1e-2       # what the check refused
    intact = bundle_lib.load_bundle(bundle_dir)
    assert intact.history.seen.tolist() == [0, 0]                         # the example left no history


def test_bundle_files_follow_the_umask(bundle_dir):
    files = {p.name: p.stat().st_mode & 0o777 for p in bundle_dir.iterdir()}
    assert bundle_lib.PARAMS in files
    assert files == dict.fromkeys(files, 0o666 & ~umask())
    assert bundle_dir.stat().st_mode & 0o777 == 0o777 & ~umask()


def test_wrong_inputs_name_the_field(bundle_dir, observation):
    policy = bundle_lib.load_bundle(bundle_dir)
    good = observation(2)
    with pytest.raises(ValueError, match=r"observation.images: expected \(B, 4, H, W, 3\) uint8"):
        policy({**vars(good), "images": good.images[:, :3]})
    with pytest.raises(ValueError, match="observation.nav_route_len: missing"):
        policy({k: v for k, v in vars(good).items() if k != "nav_route_len"})
    with pytest.raises(ValueError, match=r"observation.gnss_pose: expected shape \(2, 3\)"):
        policy({**vars(good), "gnss_pose": np.zeros((2, 2))})
    inputs = policy.inputs(good)
    inputs["tokens"] = inputs["tokens"][:, :-1]
    with pytest.raises(bundle_lib.BundleError, match="input tokens is"):
        policy.compiled_act(inputs)


def test_export_refuses_an_existing_folder_and_bad_options(sft_run, tmp_path):
    workdir, _, _ = sft_run
    occupied = tmp_path / "occupied"
    occupied.mkdir()
    (occupied / "config.json").write_text("{}")
    with pytest.raises(ValueError, match="exists and is not an empty directory"):
        export.export_bundle(occupied, *policy_checkpoint.restore(workdir)[:2])
    assert [p.name for p in occupied.iterdir()] == ["config.json"]
    with pytest.raises(SystemExit):
        export_cli.main(["--workdir", str(workdir), "--out", str(tmp_path / "b"), "--platforms", "cpu,gameboy"])
    assert not (tmp_path / "b").exists()


def test_navfom7b_export_lowers_from_shapes_alone():
    config = config_lib.load_config("configs/sft.py:navfom7b")
    record = recipe.policy_record(config, recipe.model_config(config))
    report = export.dry_run(record, batch=1, dtype="bfloat16", platforms=("cpu", "cuda", "tpu"))
    assert set(report["platforms"]) == {"cpu", "cuda", "tpu"}
    assert all(p["act_bytes"] > 10_000 for p in report["platforms"].values())
    # Qwen2-7B (7.62 B) + DINOv2-L/14 (0.30 B) + SigLIP-so400m vision (0.41 B) + projector and heads.
    assert 8.2e9 < report["num_params"] < 8.6e9
    assert report["params_bytes"] == 2 * report["num_params"]
    assert report["output_shape"] == [1, 8, 3]
    assert report["input_shapes"]["images"] == ((1, 8, 4, 336, 336, 3), "uint8")


def test_the_bundle_answers_what_the_checkpoint_computes_decision_by_decision(sft_run, bundle_dir):
    # Decision by decision on the observations of a closed loop, not the ends of two closed loops
    # (chaos amplifies the rounding of two compute paths).
    workdir, _, _ = sft_run
    env = env_lib.EnvConfig(task="pointnav", split="test", route_noise="app",
                            camera=render_lib.CameraConfig(height=64, width=64))
    driving = ObservedPolicy(registry.make_policy(f"checkpoint:{workdir}"))
    rollout_lib.run(env, [10, 11], driving, max_steps=10)
    bundle = registry.make_policy(f"bundle:{bundle_dir}")
    bundle.reset(2)
    assert len(driving.seen) == 10
    for observation, answered in driving.seen:
        np.testing.assert_allclose(bundle(observation), answered, atol=1e-5)


def test_a_bfloat16_bundle_drives_close_to_float32(sft_run, tmp_path, observation):
    workdir, _, _ = sft_run
    export_cli.main(["--workdir", str(workdir), "--out", str(tmp_path / "bf16"), "--dtype", "bfloat16"])
    low = bundle_lib.load_bundle(tmp_path / "bf16")
    assert low.manifest["dtype"] == "bfloat16"
    assert {str(np.asarray(x).dtype) for x in jax.tree.leaves(low.params)} == {"bfloat16"}
    example, trajectory = low.example()
    low.reset(1)
    np.testing.assert_allclose(low(example), trajectory, atol=low.manifest["example_tolerance"])
    reference = policy_checkpoint.load_policy(workdir)
    obs = observation(1)
    low.reset(1)
    reference.reset(1)
    np.testing.assert_allclose(low(obs), reference(obs), atol=0.1)
