"""A drive written as it happens: each decision becomes a step of a ``teleop`` episode dataset
(``data.episodes``), the RFT pipeline's sim-real data.

A step holds the cameras' frames at their native resolution, the GNSS pose (and the true pose
where a simulator knows it), the route, and the executed trajectory (zeros on a stop) as action
and target. Its reward terms are the simulator's where there is one; otherwise completion =
progress along the route / its length, deviation = beyond ``corridor_m`` of it, collision = the
operator's contact marks. Per step the side file's meta keeps the decision's stop reason, round
trip, lateness, missed ticks and operator takeover (``steps``); per episode how it ended
(``end``), ``truncated`` (cut short: no terminal state) and the model the server named.

Each step is on disk once the next decision is made (``data.episodes.EpisodeStream``), and the
episode is committed when it ends, when the loop is interrupted, or, for a process that was
killed, at the next recording into the same folder.
"""
from __future__ import annotations

import dataclasses
import functools
import os
import queue
import threading
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from urbanvla_jax import geometry
from urbanvla_jax.data import episodes as E
from urbanvla_jax.serving.sensors import Reading

CAMERA_NAMES = ("front", "left", "right", "rear")


def camera_name(i: int) -> str:
    return CAMERA_NAMES[i] if i < len(CAMERA_NAMES) else f"camera{i}"


@dataclasses.dataclass
class Decision:
    """One tick of the loop.

    index: decisions before it; time_s: the tick (loop clock, seconds); trajectory: the (N, 3)
    command executed, or None; stop: why the robot was stopped instead, or None;
    round_trip_ms: the server's reply time, when asked;
    server_timings_ms: its stages; late: a reply discarded for coming after one decision from
    capture; takeover: the operator had taken over; missed_ticks: ticks skipped before it.
    """
    index: int
    time_s: float
    trajectory: np.ndarray | None
    stop: str | None
    round_trip_ms: float | None = None
    server_timings_ms: dict | None = None
    late: bool = False
    takeover: bool = False
    missed_ticks: int = 0

    def extras(self) -> dict:
        """The JSON the recording keeps of it beside the step."""
        return {"stop": self.stop, "round_trip_ms": self.round_trip_ms, "server_timings_ms": self.server_timings_ms,
                "late": self.late, "takeover": self.takeover, "missed_ticks": self.missed_ticks,
                "tick_s": self.time_s}


def dataset_info(*, image_shapes: Sequence[tuple[int, int]], azimuths: Sequence[float], hfov_deg: Sequence[float],
                 period_s: float, num_waypoints: int, image_codec: str = "png") -> E.DatasetInfo:
    """The teleop dataset's info: one camera per azimuth, at its native (H, W) and field of view;
    frames stored in ``image_codec`` (``data.episodes.IMAGE_CODECS``)."""
    if not len(image_shapes) == len(azimuths) == len(hfov_deg):
        raise ValueError(f"cameras: {len(image_shapes)} image sizes, {len(azimuths)} azimuths and "
                         f"{len(hfov_deg)} fields of view; expected one of each per camera")
    cameras = tuple(E.CameraInfo(camera_name(i), float(a), int(h), int(w), float(f))
                    for i, ((h, w), a, f) in enumerate(zip(image_shapes, azimuths, hfov_deg)))
    return E.DatasetInfo(source="teleop", split="train", task="", cameras=cameras, decision_dt_s=period_s,
                         num_waypoints=num_waypoints, image_codec=image_codec)


def _check_existing(root: str, info: E.DatasetInfo) -> None:
    """A folder that already holds a recording must hold one of the same cameras and rate."""
    path = os.path.join(root, E.MANIFEST)
    if not os.path.exists(path):
        return
    earlier = E.DatasetInfo.from_json(E.load_json(path, "manifest"))
    for field in ("cameras", "decision_dt_s", "num_waypoints", "source"):
        if getattr(earlier, field) != getattr(info, field):
            raise ValueError(f"--record {root}: holds a recording whose {field} is {getattr(earlier, field)}, "
                             f"this drive's is {getattr(info, field)}; record into another folder")


class Recorder:
    """Writes drives into ``root`` as episodes (numbered after those already there).

    The writing (image encoding, syncing to disk) runs in a thread of its own, so the loop never
    waits for it: PNG-encoding four 1080p frames takes about 0.3 s of a 2-core CPU, most of a
    decision. At most ``max_queued`` decisions wait to be written (then ``add`` waits); ``end``
    and ``close`` return once everything before them is on disk. A write that fails is raised
    by the next call."""

    def __init__(self, root: str, info: E.DatasetInfo, *, corridor_m: float = 5.0, max_queued: int = 16):
        _check_existing(root, info)
        self.info, self.corridor_m = info, corridor_m
        self.writer = E.DatasetWriter(root, info)
        self.recovered = self.writer.recover_partial()
        if self.recovered:
            self.writer.invalidate()
        self._stream: E.EpisodeStream | None = None
        self._pending: tuple | None = None
        self._jobs: queue.Queue = queue.Queue(max_queued)
        self._failure: BaseException | None = None
        self._worker = threading.Thread(target=self._work, daemon=True, name="recorder")
        self._worker.start()

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            try:
                if job is None:
                    return
                if self._failure is None:
                    job()
            except Exception as e:  # noqa: BLE001 -- reported to the loop by its next call
                self._failure = e
            finally:
                self._jobs.task_done()

    def _submit(self, job: Callable[[], object], *, wait: bool = False) -> None:
        self._raise_failure()
        self._jobs.put(job)
        if wait:
            self._jobs.join()
            self._raise_failure()

    def _raise_failure(self) -> None:
        if self._failure is not None:
            raise RuntimeError(f"--record {self.writer.root}: writing failed: {self._failure}") from self._failure

    def begin(self, route: np.ndarray, meta: Mapping | None = None) -> int:
        """Starts an episode along ``route`` (M, 2) world metres; returns its index."""
        index = []
        self._submit(lambda: index.append(self._begin(route, meta)), wait=True)
        return index[0]

    def _begin(self, route: np.ndarray, meta: Mapping | None) -> int:
        if self._stream is not None:
            raise RuntimeError("Recorder.begin: the previous episode was not ended")
        route = geometry.check_polyline(np.asarray(route, np.float64), "route")
        used = self.writer.committed_episodes()
        index = (max(used) + 1) if used else 0
        ids = E.route_id(index, "reference"), E.route_id(index, "nav")
        self._stream = self.writer.stream(index, {ids[0]: route, ids[1]: route})
        self._route, self._arc, self._ids = route, geometry.arc_length(route), ids
        self._meta, self._first_capture, self._best = dict(meta or {}), None, 0.0
        self.writer.invalidate()
        return index

    def _progress(self, pose: np.ndarray | None):
        if pose is None or not np.all(np.isfinite(pose[:2])):
            return None
        return geometry.project(self._route, np.asarray(pose[:2], np.float64), self._arc)

    def add(self, reading: Reading, decision: Decision, *, true_pose: np.ndarray | None = None,
            terms: E.RewardTerms | None = None, contact: bool = False) -> None:
        """One decision of the episode (a reading without images is not recorded). ``terms``: the
        simulator's reward terms of its transition; else they come from the route. Writes the
        decision before it (whose completion gain needs this one's pose)."""
        if reading.images is not None:
            self._submit(functools.partial(self._add, reading, decision, true_pose, terms, contact))

    def _add(self, reading, decision, true_pose, terms, contact) -> None:
        if self._first_capture is None:
            self._first_capture = reading.capture_time
        self._write_pending(self._progress(true_pose if true_pose is not None else reading.gnss_pose), done=False)
        self._pending = (reading, decision, true_pose, terms, contact)

    def _write_pending(self, after, *, done: bool) -> None:
        if self._pending is None:
            return
        reading, decision, true_pose, terms, contact = self._pending
        here = self._progress(true_pose if true_pose is not None else reading.gnss_pose)
        if terms is None:
            after = after if after is not None else here
            gain = 0.0 if after is None else max(float(after.arc_m) - self._best, 0.0)
            self._best += gain
            terms = E.RewardTerms(gain / max(float(self._arc[-1]), 1e-6), contact,
                                  bool(here is not None and abs(float(here.lateral_m)) > self.corridor_m))
        n = self.info.num_waypoints
        executed = decision.trajectory if decision.trajectory is not None else np.zeros((n, 3), np.float32)
        gnss = np.nan_to_num(reading.gnss_pose if reading.gnss_pose is not None else np.zeros(3))
        pose = true_pose if true_pose is not None else gnss
        self._stream.append(E.StepRecord(
            images=reading.images, pose=np.asarray(pose, np.float32), gnss_pose=np.asarray(gnss, np.float32),
            reference_route_id=self._ids[0], nav_route_id=self._ids[1], action=executed,
            expert_trajectory=executed, reward_terms=terms, done=done,
            time_s=reading.capture_time - self._first_capture), decision.extras())
        self._pending = None

    def end(self, *, terminal: bool, reason: str, meta: Mapping | None = None) -> None:
        """Ends the episode: its last step is ``done`` when ``terminal`` (the episode reached a
        terminal state), else the episode is ``truncated``; ``reason`` says how it ended. Returns
        once the episode is committed."""
        self._submit(functools.partial(self._end, terminal, reason, meta), wait=True)

    def _end(self, terminal: bool, reason: str, meta: Mapping | None) -> None:
        if self._stream is None:
            return
        self._write_pending(None, done=terminal)
        self._stream.commit({**self._meta, **dict(meta or {}), "end": reason, "truncated": not terminal})
        self._stream = None

    def close(self) -> dict | None:
        """Waits for the writes, stops the writing thread and rebuilds the dataset's manifest over
        every committed episode (None when there is none)."""
        self._jobs.join()
        self._jobs.put(None)
        self._worker.join()
        self._raise_failure()
        if not self.writer.committed_episodes():
            return None
        return self.writer.finalize()
