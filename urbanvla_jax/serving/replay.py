"""``python -m urbanvla_jax.replay``: see what a recorded drive saw and did, and what a policy
would have done.

    python -m urbanvla_jax.replay DRIVE [--episode 0] [--video drive.mp4] [--rerun drive.rrd]
        [--policy bundle:DIR|checkpoint:RUN|remote:ws://HOST:PORT] [--json replay.json]

``DRIVE`` is a ``deploy --record`` folder. ``--video`` writes an mp4 with, per decision, the
cameras above a map of the route (orange, dashed), the path driven so far (red), the executed
trajectory (blue) and the policy's (magenta), captioned with the decision's stop reason and
round trip. ``--rerun`` writes the episode as a Rerun recording (``rerun_log.write_drive``,
``docs/rerun.md``; the ``rerun`` extra): the cameras, the routes, the roadbook, the robot, the
executed trajectory and the policy's, and the stops, late replies, takeovers and contacts as
events, on a ``decision`` and a ``time`` timeline. ``--policy`` plays the episode's
observations (frames at their capture times, GNSS poses, the route and the app's turns) through
the policy with a fresh camera history and reports, per decision the robot executed, how far
the policy's waypoints lie from the executed ones (metres); the policy is given only the
decisions whose reply the robot received, as the server's camera history held only those, and
its history starts again where the server's did (a reconnect, a restarted history). Frames
recorded as JPEG (the default for real cameras) differ from what was served by the codec's
loss. The summary goes to stdout as JSON.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Sequence

import cv2
import numpy as np

from urbanvla_jax import geometry, rerun_log, viz
from urbanvla_jax.data import episodes as E
from urbanvla_jax.policy import registry
from urbanvla_jax.serving import safety
from urbanvla_jax.serving.client import robot_observation, with_batch_axis

MAP_PX = 384
ROUTE_RGB, PATH_RGB, EXECUTED_RGB, POLICY_RGB = (255, 150, 0), (230, 30, 30), (30, 90, 230), (210, 40, 200)


def episode_of(dataset: E.Dataset, episode: int) -> tuple[list[E.StepRecord], np.ndarray, dict]:
    """(steps, the route (M, 2) world metres, the episode's meta) of a recorded episode."""
    if not 0 <= episode < dataset.num_episodes:
        raise ValueError(f"--episode: expected 0..{dataset.num_episodes - 1}, got {episode}")
    meta = dataset.episodes[episode].get("meta")
    if not isinstance(meta, dict):
        raise ValueError(f"{dataset.root}: episode {episode} has no meta (expected the recording's map of what "
                         f"the drive was)")
    steps = list(dataset.iter_episode(episode))
    return steps, dataset.route(steps[0].nav_route_id), meta


def step_extras(meta: dict) -> list[dict]:
    """The per-step records of a recorded episode's ``meta`` (``recording.Decision.extras``): a
    record that is not a map (a damaged or edited recording) counts as none."""
    extras = meta.get(E.STEP_EXTRAS)
    return [e if isinstance(e, dict) else {} for e in extras] if isinstance(extras, list) else []


def observation(step: E.StepRecord, route: np.ndarray, turns: list | None) -> dict:
    """The observation ``deploy`` sent at a recorded step (``client.robot_observation``), with the
    batch axis of 1."""
    return with_batch_axis(robot_observation(images=step.images, gnss_pose=step.gnss_pose, nav_route=route,
                                             image_time=step.time_s, turns=turns))


def served(extras: Sequence[dict], num_steps: int) -> list[bool]:
    """Which steps the server answered with a trajectory (``round_trip_ms`` recorded): only their
    frames are in the server's camera history, so only they are played back."""
    return [t < len(extras) and isinstance(extras[t], dict) and extras[t].get("round_trip_ms") is not None
            for t in range(num_steps)]


def history_restarts(extras: Sequence[dict], sent: Sequence[bool]) -> list[bool]:
    """Which ``sent`` steps the server answered from an empty camera history: the first on a new
    connection (``connection`` recorded: a reconnect starts a new history) and those whose reply
    said ``history_restarted``."""
    restarts, connection = [], None
    for t, was_sent in enumerate(sent):
        extra = extras[t] if was_sent else {}
        restarts.append(was_sent and (extra.get("connection") != connection or bool(extra.get("history_restarted"))))
        connection = extra.get("connection") if was_sent else connection
    return restarts


def replay_policy(policy, steps, route, turns, sent: Sequence[bool], max_step_m: float | None = None,
                  restarts: Sequence[bool] | None = None) -> list[np.ndarray | None]:
    """The policy's (N, 3) trajectory at every ``sent`` step (None at the others), from a fresh
    camera history holding what the server's held (emptied again at the ``restarts`` steps), cut
    at ``max_step_m`` as the robot cut what it executed (``safety.clip_trajectory``)."""
    policy.reset(1)
    restarts = restarts or [False] * len(steps)
    out: list[np.ndarray | None] = []
    for step, was_sent, restart in zip(steps, sent, restarts):
        if restart:
            policy.reset(1)
        trajectory = np.asarray(policy(observation(step, route, turns)))[0] if was_sent else None
        if trajectory is not None and max_step_m is not None:
            trajectory = safety.clip_trajectory(trajectory, max_step_m)
        out.append(trajectory)
    return out


def waypoint_gaps(executed: np.ndarray, replayed: np.ndarray) -> float:
    """Largest distance (metres) between matching waypoints of two (N, 3) trajectories."""
    return float(np.max(np.linalg.norm(executed[:, :2] - replayed[:, :2], axis=1)))


def _to_world(pose: np.ndarray, trajectory: np.ndarray) -> np.ndarray:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return pose[:2] + trajectory[:, :2] @ np.array([[c, s], [-s, c]])


def drive_map(route: np.ndarray, path: np.ndarray, pose: np.ndarray, executed: np.ndarray | None,
              replayed: np.ndarray | None, size_px: int = MAP_PX) -> np.ndarray:
    """(size, size, 3) uint8 top-down map, north up, framing the route and the driven path:
    the route, the path so far (``path`` (T, 2) world metres), and the executed and replayed
    (N, 3) egocentric trajectories drawn from ``pose``."""
    points = np.concatenate([route, path])
    lo, hi = points.min(0) - 3.0, points.max(0) + 3.0
    scale = (size_px - 1) / max(float(np.max(hi - lo)), 1e-6)

    def px(xy):
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        return np.round(np.stack([(xy[:, 0] - lo[0]) * scale, size_px - 1 - (xy[:, 1] - lo[1]) * scale], -1)
                        ).astype(np.int32).reshape(-1, 1, 2)

    image = np.full((size_px, size_px, 3), 245, np.uint8)
    cv2.polylines(image, [px(route)], False, ROUTE_RGB, 2, cv2.LINE_AA)
    if len(path) > 1:
        cv2.polylines(image, [px(path)], False, PATH_RGB, 2, cv2.LINE_AA)
    for trajectory, colour in ((executed, EXECUTED_RGB), (replayed, POLICY_RGB)):
        if trajectory is not None and np.isfinite(pose).all():
            cv2.polylines(image, [px(np.concatenate([pose[None, :2], _to_world(pose, trajectory)]))], False,
                          colour, 2, cv2.LINE_AA)
    if np.isfinite(pose).all():
        cv2.circle(image, tuple(int(v) for v in px(pose[:2])[0, 0]), 4, (20, 20, 20), -1, cv2.LINE_AA)
    return image


def _caption(image: np.ndarray, lines: Sequence[str]) -> np.ndarray:
    image = np.ascontiguousarray(image)
    for i, text in enumerate(lines):
        y = image.shape[0] - 8 - 16 * (len(lines) - 1 - i)
        cv2.putText(image, text[:70], (6, y), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    return image


def executed_trajectory(step: E.StepRecord, extra: dict) -> np.ndarray | None:
    """The (N, 3) trajectory the robot executed at a recorded step; None where it executed none
    (a stop, or an operator's takeover: zeros recorded)."""
    return None if extra.get("stop") or not np.any(step.action) else step.action


def write_video(path: str, steps, route, extras: list[dict], replayed: list[np.ndarray] | None, fps: float,
                names: Sequence[str]) -> str:
    """The mp4 of an episode (``viz.write_episode_video``: the cameras above ``drive_map``)."""
    maps = []
    for t, step in enumerate(steps):
        extra = extras[t] if t < len(extras) else {}
        pose = np.asarray(step.gnss_pose if step.gnss_pose is not None else step.pose, np.float64)
        path_so_far = np.stack([np.asarray(s.pose[:2], np.float64) for s in steps[:t + 1]])
        image = drive_map(route, path_so_far, pose, executed_trajectory(step, extra),
                          None if replayed is None else replayed[t])
        rtt = extra.get("round_trip_ms")
        maps.append(_caption(image, [f"decision {t}  t={step.time_s:.2f} s" + (f"  rtt {rtt:.0f} ms" if rtt else ""),
                                     f"stop: {extra['stop']}" if extra.get("stop") else
                                     ("operator" if extra.get("takeover") else "executed")]))
    return viz.write_episode_video(path, [s.images for s in steps], maps, fps=fps, names=names)


def main(argv: Sequence[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m urbanvla_jax.replay", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("drive", help="a folder written by deploy --record")
    parser.add_argument("--episode", type=int, default=0)
    parser.add_argument("--video", default="", help="write the episode's mp4 here")
    parser.add_argument("--policy", default="", help="bundle:DIR | checkpoint:RUN | remote:ws://HOST:PORT")
    parser.add_argument("--rerun", default="", help="write the episode as a Rerun recording (.rrd) here")
    parser.add_argument("--json", default="", help="write the summary here too")
    args = parser.parse_args(argv)
    if args.policy and not args.policy.startswith(registry.PREFIXES):
        parser.error(f"--policy: expected bundle:DIR, checkpoint:RUN or remote:URL, got {args.policy!r}")
    if not (args.video or args.policy or args.rerun):
        parser.error("nothing to do: give --video, --rerun and / or --policy")
    if args.rerun and os.path.isdir(args.rerun):
        parser.error(f"--rerun: {args.rerun} is a directory; expected the path of an .rrd file")
    if args.rerun:
        rerun_log.require()
    dataset = E.open_dataset(args.drive)
    steps, route, meta = episode_of(dataset, args.episode)
    extras = step_extras(meta)
    summary = {"drive": os.path.abspath(args.drive), "episode": args.episode, "decisions": len(steps),
               "end": meta.get("end"), "truncated": meta.get("truncated"),
               "stops": sum(1 for e in extras if e.get("stop")),
               "late_replies": sum(1 for e in extras if e.get("late")),
               "driven_m": float(geometry.arc_length(np.stack([s.pose[:2] for s in steps]).astype(np.float64))[-1])}
    if len(extras) < len(steps):
        summary["warning"] = (f"{len(steps) - len(extras)} of {len(steps)} steps have no per-step record "
                              f"({E.STEP_EXTRAS}); they count as not served and are not compared")
        print(f"replay: {args.drive} episode {args.episode}: {summary['warning']}", file=sys.stderr)
    replayed, policy = None, None
    if args.policy:
        policy = registry.make_policy(args.policy, num_waypoints=dataset.info.num_waypoints)
        sent = served(extras, len(steps))
        replayed = replay_policy(policy, steps, route, meta.get("turns"), sent, meta.get("max_step_m"),
                                 history_restarts(extras, sent))
        executed = [t for t, s in enumerate(steps) if sent[t] and not extras[t].get("stop") and np.any(s.action)]
        gaps = [waypoint_gaps(steps[t].action, replayed[t]) for t in executed]
        summary["policy"] = {"name": args.policy, "compared_decisions": len(gaps),
                             "max_waypoint_gap_m": max(gaps) if gaps else None,
                             "mean_max_waypoint_gap_m": float(np.mean(gaps)) if gaps else None}
    if args.video:
        names = [c.name for c in dataset.info.cameras]
        summary["video"] = write_video(args.video, steps, route, extras, replayed, 1.0 / dataset.info.decision_dt_s,
                                       names)
    if args.rerun:
        summary["rerun"] = rerun_log.write_drive(
            args.rerun, f"{os.path.basename(os.path.abspath(args.drive))} episode {args.episode}", steps,
            reference_route=dataset.route(steps[0].reference_route_id), nav_route=route, extras=extras,
            executed=[executed_trajectory(s, extras[t] if t < len(extras) else {}) for t, s in enumerate(steps)],
            predicted=replayed, turn_rows=meta.get("turns"), end=meta.get("end"),
            camera_names=[c.name for c in dataset.info.cameras],
            roadbook_m=rerun_log.roadbook_extent(getattr(policy, "spec", None)))
    print(json.dumps(summary))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(summary, f, indent=1)
    return summary
