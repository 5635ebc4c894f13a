"""Do the encoders see the walkway? Linear probes of frozen vision features on held-out frames.

    python bench/perception.py --run RUN [--sft SFT_RUN] [--splits test,unseen] \
        [--train-groups 96] [--heldout-groups 64] [--heldout-scenes 24] [--seed 10000] [--json OUT]

RUN is a perception run (``configs/perception.py``); SFT_RUN, optionally, an SFT run of the same
preset (its encoders, e.g. those of a run trained from scratch). For (a) freshly initialised
encoders, (b) SFT_RUN's encoders, (c) RUN's encoders and (d) RUN's encoders fed mid-grey held-out
frames, it prints per held-out split (scenes ``seed ..``, 10,000 and up: used by no training or
tuning) patch semantic accuracy, walkable-vs-not IoU, depth AbsRel and the walkway probe's
lateral-offset and heading MAE (``train.probe``: ridge fitted on train-split frames), beside the
MAE of predicting the fit frames' mean, and where (c)'s walkway probe errs: by how far the route
runs off the street axes and by the distance to its next corner. Then the stage's cost: frames rendered per second with
labels (one thread, scenes already built) and frames trained per second (a short timed run of the
stage's step on prepared batches), and the training time they imply for the run's steps.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np

from urbanvla_jax.data import perception as frames_lib
from urbanvla_jax.models.perception import init_params
from urbanvla_jax.parallel import mesh as mesh_lib
from urbanvla_jax.policy import checkpoint as policy_checkpoint
from urbanvla_jax.sim import walkway as walkway_lib
from urbanvla_jax.train import loop, perception, probe


def _row(name: str, split: str, scores: dict) -> str:
    return (f"| {name} | {split} | {scores['semantic_accuracy']:.3f} | {scores['walkable_iou']:.3f} | "
            f"{scores['depth_absrel']:.3f} | {scores['lateral_m_mae']:.3f} | {scores['heading_rad_mae']:.3f} | "
            f"{scores['geometry_mean_baseline_lateral_m_mae']:.3f} / "
            f"{scores['geometry_mean_baseline_heading_rad_mae']:.3f} |")


def _off_axis(world_heading: np.ndarray) -> np.ndarray:
    """(N,) rad: how far route directions are from the nearest street axis (the grid's x or y)."""
    return np.abs((world_heading + np.pi / 4) % (np.pi / 2) - np.pi / 4)


def _breakdown(source: frames_lib.FrameSource, groups: int, fit: dict, heldout: dict, vision, encoder) -> dict:
    """Where the stage's walkway probe errs on the held-out frames: its lateral / heading MAE by
    how far the route runs off the street axes and by the distance to the next route corner, and
    the share of off-axis frames for chord windows of 1-6 m."""
    draws = [source.draw(g) for g in range(groups)]
    yaw = np.concatenate([poses[:, 2] for _, poses in draws])
    off = _off_axis(heldout["geometry"][:, 1] + yaw)
    errors, _ = probe.walkway_errors({**fit, "features": probe.encode(vision, encoder, fit["images"])},
                                     {**heldout, "features": probe.encode(vision, encoder, heldout["images"])})
    corner = heldout["geometry"][:, 4]
    out = {"off_axis_share_0.1": float((off > 0.1).mean()), "off_axis_share_0.3": float((off > 0.3).mean())}
    for name, values, edges in (("off_axis_rad", off, (0.0, 0.03, 0.1, 0.3, np.inf)),
                                ("corner_m", corner, (0.0, 3.0, 6.0, 10.0, np.inf))):
        for lo, hi in zip(edges[:-1], edges[1:]):
            sel = (values >= lo) & (values < hi)
            if sel.any():
                out[f"{name} [{lo:g}, {hi:g})"] = {"frames": int(sel.sum()),
                                                   "lateral_m_mae": float(errors[sel, 0].mean()),
                                                   "heading_rad_mae": float(errors[sel, 1].mean())}
    for window in (1.0, 2.0, 4.0, 6.0):
        labels = [walkway_lib.walkway_geometry(scene.world, scene.route, poses,
                                               walkway_lib.WalkwayConfig(heading_window_m=window))[:, 1]
                  for scene, poses in draws]
        out[f"off_axis_share_0.1_window_{window:g}m"] = float((_off_axis(np.concatenate(labels) + yaw) > 0.1).mean())
    return out


def _stage_cost(config, steps: int = 10) -> dict:
    """Frames/s of the labelled renderer and of the stage's train step (batches prepared first)."""
    source = perception.frame_source(config, seed=config.seed + 7)
    source.frames(8)                                     # the groups' scenes and the compile
    start = time.perf_counter()
    source.frames(8)
    render = 8 * config.data.frames_per_group / (time.perf_counter() - start)
    task = perception.make_task(config, make_data=lambda: None)
    batch_size = int(config.batch_size)
    mesh = mesh_lib.make_mesh(dict(config.mesh), None)
    with mesh_lib.use_mesh(mesh):
        init, _, _ = loop.create_state(task, mesh, jax.random.key(0))
        state = init(jax.random.key(0))
        step = jax.jit(task.step, donate_argnums=0)
        batch = {k: v[:batch_size] for k, v in source.frames(-(-batch_size // config.data.frames_per_group)).items()}
        state, metrics = step(state, batch)
        jax.block_until_ready(metrics)
        start = time.perf_counter()
        for _ in range(steps):
            state, metrics = step(state, batch)
        jax.block_until_ready(metrics)
        train = steps * batch_size / (time.perf_counter() - start)
    frames = config.steps * batch_size
    return {"render_frames_per_s": render, "train_frames_per_s": train,
            "implied_stage_s": frames / train + frames / render}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True, help="perception run directory")
    parser.add_argument("--sft", default=None, help="an SFT run of the same preset, for (b)")
    parser.add_argument("--splits", default="test,unseen")
    parser.add_argument("--train-groups", type=int, default=96)
    parser.add_argument("--heldout-groups", type=int, default=64)
    parser.add_argument("--heldout-scenes", type=int, default=24)
    parser.add_argument("--seed", type=int, default=10_000)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    if args.seed < 10_000:
        parser.error(f"--seed: held-out scenes start at 10,000 (seeds below are for development), got {args.seed}")
    run = Path(args.run).expanduser().resolve()
    trained, config, step = perception.restore_params(run, field="--run")
    model = perception.make_model(config)
    image_size = tuple(perception.model_config(config).image_size)
    encoders = {"(a) fresh": jax.device_get(loop._values(init_params(model, jax.random.key(config.seed), image_size)))
                [perception.ENCODER]}
    if args.sft:
        record, params, _ = policy_checkpoint.restore(args.sft, field="--sft")
        perception.check_fits(config, record.model, field="--sft")
        encoders["(b) SFT"] = params["visual"]["encoder"]
    encoders["(c) perception"] = trained[perception.ENCODER]
    fit = perception.frame_source(config, seed=config.seed + 1).frames(args.train_groups)
    print(f"perception run {run} (step {step}); probe fitted on {len(fit['images'])} train-split frames\n")
    header = ["encoders", "split", "semantic acc", "walkable IoU", "depth AbsRel", "lateral MAE m",
              "heading MAE rad", "mean-predictor MAE m / rad"]
    print("| " + " | ".join(header) + " |\n|" + "---|" * len(header), flush=True)
    results: dict = {"run": str(run), "step": step, "fit_frames": len(fit["images"])}
    for split in args.splits.split(","):
        source = frames_lib.FrameSource(
            perception.frame_config(config, split=split, scenes=args.heldout_scenes, scene_seed=args.seed,
                                    seed=args.seed), model.vision.patch_grid)
        heldout = source.frames(args.heldout_groups)
        for name, params in encoders.items():
            scores = probe.probe_encoder(model.vision, params, fit, heldout)
            results[f"{name}/{split}"] = scores
            print(_row(name, split, scores), flush=True)
        scores = probe.probe_encoder(model.vision, trained[perception.ENCODER], fit, heldout, grey=True)
        results[f"(d) perception, grey frames/{split}"] = scores
        print(_row("(d) perception, grey frames", split, scores), flush=True)
        results[f"(c) breakdown/{split}"] = _breakdown(source, args.heldout_groups, fit, heldout, model.vision,
                                                       trained[perception.ENCODER])
    for key in [k for k in results if k.startswith("(c) breakdown/")]:
        print(f"\n{key}: " + json.dumps(results[key], indent=1))
    cost = _stage_cost(config)
    cost["images_per_frame"] = model.num_cameras
    results["cost"] = cost
    print(f"\nlabelled rendering {cost['render_frames_per_s']:.0f} frames/s; training "
          f"{cost['train_frames_per_s']:.0f} frames/s ({cost['train_frames_per_s'] * model.num_cameras:.0f} images/s); "
          f"{config.steps} steps of {config.batch_size} frames: {cost['implied_stage_s']:.0f} s of rendering and "
          f"training (plus scene generation, compilation and the final probe)")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
