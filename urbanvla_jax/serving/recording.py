"""A drive written as it happens: each decision becomes a step of a ``teleop`` episode dataset
(``data.episodes``), the RFT pipeline's sim-real data.

A step holds the cameras' frames at their native resolution, the GNSS pose (and the true pose
where a simulator knows it), the route, and the executed trajectory (zeros on a stop) as action
and target. Its reward terms are the simulator's where there is one; otherwise completion =
progress along the route / its length, deviation = beyond ``corridor_m`` of it, collision = the
operator's contact marks. Per step the side file's meta keeps the decision's stop reason, round
trip, lateness, missed ticks and operator takeover (``step_extras``); per episode how it ended
(``end``), ``truncated`` (cut short: no terminal state) and the model the server named.

Each step is written to disk (``data.episodes.EpisodeStream``) by the recorder's thread once
the next decision is made, and the episode is committed when it ends, when the loop is
interrupted, or, for a process that was killed, at the next recording into the same folder
(what was still queued in memory is lost with the process). Takeover and stop steps hold zeros
as their action and target (what the operator drove is not known to the loop); the training
pipeline skips the takeovers, and in SFT the stops (``data.pipeline.NavigationSampler.unlabelled``).

What the recorder does so that nothing destroys a recording:

* one live recorder per folder: ``LOCK`` holds its pid, host and start time, taken before the
  folder is touched (``folder_lock.FolderLock``); a second is refused naming the holder, and a
  lock whose process is gone (same host) is taken over;
* it writes only into a new or empty folder or one of earlier drives (``RIG``): an existing file,
  another dataset, or a folder it cannot write is refused before anything is written;
* a killed drive's episode is recovered with every step that validates, in order, at its
  recorded times; what was dropped, and the steps kept without their extras, are warned of and
  named in the episode's meta (``recovery``), which also keeps the meta its drive began with and
  ends ``data.episodes.RECOVERED_END``;
* an episode that fails its checks (a flipped bit) is moved whole to ``damaged/`` (warned of and
  listed in the manifest's ``damaged``), and the manifest is rebuilt over the episodes that read.
"""
from __future__ import annotations

import dataclasses
import functools
import os
import queue
import threading
from collections.abc import Mapping, Sequence

import numpy as np

from urbanvla_jax import geometry
from urbanvla_jax.data import episodes as E
from urbanvla_jax.folder_lock import FolderLock
from urbanvla_jax.serving.sensors import Reading

CAMERA_NAMES = ("front", "left", "right", "rear")


def camera_name(i: int) -> str:
    """The name of camera ``i`` of a rig (front, left, right, rear, then camera4, ...)."""
    return CAMERA_NAMES[i] if i < len(CAMERA_NAMES) else f"camera{i}"


@dataclasses.dataclass
class Decision:
    """One tick of the loop.

    index: decisions before it; time_s: when it was made (loop clock, seconds); trajectory: the (N, 3)
    command executed, or None; stop: why the robot was stopped instead, or None;
    round_trip_ms: the server's reply time, when asked;
    server_timings_ms: its stages; late: a reply discarded for coming after one decision from
    capture; takeover: the operator had taken over; missed_ticks: ticks skipped before it;
    model_sha256: the content digest of the model that answered; connection: the client's
    connection it answered on (a new one starts an empty camera history on the server);
    history_restarted: the server restarted the camera history at this request.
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
    model_sha256: str | None = None
    connection: int | None = None
    history_restarted: bool = False

    def extras(self) -> dict:
        """The JSON the recording keeps of it beside the step."""
        return {"decision": self.index, "decided_s": self.time_s, "stop": self.stop,
                "round_trip_ms": self.round_trip_ms, "server_timings_ms": self.server_timings_ms, "late": self.late,
                "takeover": self.takeover, "missed_ticks": self.missed_ticks, "model_sha256": self.model_sha256,
                "connection": self.connection, "history_restarted": self.history_restarted}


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


RIG = "recording.json"            # the dataset info of the first drive into a folder, kept from its start
RIG_FIELDS = ("source", "cameras", "decision_dt_s", "num_waypoints", "image_codec")
LOCK = "record.lock"              # pid, host and start time of the recorder writing into a folder


def check_folder(root: str) -> None:
    """ValueError, before anything is written, when ``root`` is an existing file, or a folder that
    is not empty and holds no drive recording (``RIG``, or the ``LOCK`` of a recorder that did not
    get as far as writing it)."""
    if os.path.exists(root) and not os.path.isdir(root):
        raise ValueError(f"--record: {root} is a file; expected a folder for the recording (new, empty, or "
                         "one of earlier drives)")
    found = sorted(os.listdir(root)) if os.path.isdir(root) else []
    if found and RIG not in found and LOCK not in found:
        raise ValueError(f"--record: {root} is not empty and holds no drive recording (no {RIG}; found "
                         f"{found[:5]}); expected a new or empty folder, or one of earlier drives: record "
                         "into another folder")


def _check_rig(root: str, info: E.DatasetInfo) -> None:
    """A folder that already holds a recording must hold one of the same cameras, rate and codec
    (``RIG``, written when the first drive into it starts, so a killed one counts too)."""
    path = os.path.join(root, RIG)
    if not os.path.exists(path):
        E.atomic_write_json(path, info.to_json())
        return
    earlier = E.DatasetInfo.from_json(E.load_json(path, "recording info"), path)
    for field in RIG_FIELDS:
        if getattr(earlier, field) != getattr(info, field):
            raise ValueError(f"--record {root}: holds a recording whose {field} is {getattr(earlier, field)}, "
                             f"this drive's is {getattr(info, field)}; record into another folder")


def _usable(pose: np.ndarray | None) -> bool:
    return pose is not None and bool(np.all(np.isfinite(pose)))


class Recorder:
    """Writes drives into ``root`` as episodes (numbered after those already there).

    The writing (image encoding, syncing to disk) runs in a thread of its own, so the loop never
    waits for it: PNG-encoding four 1080p frames takes about 0.45 s of a 2-core CPU, most of a
    decision (``bench/record_frames.py``). Up to ``max_queued`` decisions wait in memory to be
    written; a decision that finds the queue full is dropped (counted: ``dropped_steps``) rather
    than stall the loop. ``end`` and ``close`` return once everything before them is on disk; a
    write that fails is raised by the next call, and ``close`` rebuilds the manifest of what was
    committed first. A decision without frames, or without a usable pose (no fix, an unknown
    heading, and no true pose), is not recorded (``unrecorded_steps``).

    The folder is checked (``check_folder``) and locked (``LOCK``) before anything in it is
    touched, and stays locked until ``close``; then the rig is checked and the episodes of a
    killed recorder are recovered (``recovered``: their indices)."""

    def __init__(self, root: str, info: E.DatasetInfo, *, corridor_m: float = 5.0, max_queued: int = 16):
        check_folder(root)
        self.lock = FolderLock(root, LOCK, "--record")
        self.lock.acquire()
        try:
            _check_rig(root, info)
            self.writer = E.DatasetWriter(root, info)
            self.recovered = self.writer.recover_partial()
            if self.recovered:
                self.writer.invalidate()
        except BaseException:
            self.lock.release()
            raise
        self.info, self.corridor_m = info, corridor_m
        self._stream: E.EpisodeStream | None = None
        self._pending: tuple | None = None
        self._counts = {"dropped_steps": 0, "unrecorded_steps": 0}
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

    def _wait(self) -> None:
        self._jobs.join()
        self._raise_failure()

    def _raise_failure(self) -> None:
        if self._failure is not None:
            raise RuntimeError(f"--record {self.writer.root}: writing failed: {self._failure}") from self._failure

    def begin(self, route: np.ndarray, meta: Mapping | None = None) -> int:
        """Starts an episode along ``route`` (M, 2) world metres (``meta`` kept with it from now
        on); returns its index."""
        self._wait()
        if self._stream is not None:
            raise RuntimeError("Recorder.begin: the previous episode was not ended")
        route = geometry.check_polyline(np.asarray(route, np.float64), "route")
        used = self.writer.committed_episodes()
        index = (max(used) + 1) if used else 0
        ids = E.route_id(index, "reference"), E.route_id(index, "nav")
        self.writer.invalidate()
        self._stream = self.writer.stream(index, {ids[0]: route, ids[1]: route}, meta)
        self._route, self._arc, self._ids = route, geometry.arc_length(route), ids
        self._first_capture, self._best = None, 0.0
        self._counts = dict.fromkeys(self._counts, 0)
        return index

    def _progress(self, pose: np.ndarray | None):
        if pose is None or not np.all(np.isfinite(pose[:2])):
            return None
        return geometry.project(self._route, np.asarray(pose[:2], np.float64), self._arc)

    def add(self, reading: Reading, decision: Decision, *, true_pose: np.ndarray | None = None,
            terms: E.RewardTerms | None = None, contact: bool = False) -> None:
        """One decision of the episode. ``terms``: the simulator's reward terms of its
        transition; else they come from the route. Writes the decision before it (whose
        completion gain needs this one's pose)."""
        self._raise_failure()
        if reading.images is None or not (_usable(true_pose) or _usable(reading.gnss_pose)):
            self._counts["unrecorded_steps"] += 1
            return
        try:
            self._jobs.put_nowait(functools.partial(self._add, reading, decision, true_pose, terms, contact))
        except queue.Full:
            self._counts["dropped_steps"] += 1

    def _add(self, reading, decision, true_pose, terms, contact) -> None:
        if self._first_capture is None:
            self._first_capture = reading.capture_time
        self._write_pending(self._progress(true_pose if true_pose is not None else reading.gnss_pose), done=False)
        self._pending = (reading, decision, true_pose, terms, contact)

    def _write_pending(self, after, *, done: bool) -> None:
        if self._pending is None:
            return
        reading, decision, true_pose, terms, contact = self._pending
        gnss = reading.gnss_pose if _usable(reading.gnss_pose) else None
        pose = true_pose if true_pose is not None else gnss
        here = self._progress(pose)
        if terms is None:
            after = after if after is not None else here
            gain = 0.0 if after is None else max(float(after.arc_m) - self._best, 0.0)
            self._best += gain
            terms = E.RewardTerms(gain / max(float(self._arc[-1]), 1e-6), contact,
                                  bool(here is not None and abs(float(here.lateral_m)) > self.corridor_m))
        n = self.info.num_waypoints
        executed = decision.trajectory if decision.trajectory is not None else np.zeros((n, 3), np.float32)
        self._stream.append(E.StepRecord(
            images=reading.images, pose=np.asarray(pose, np.float32),
            gnss_pose=None if gnss is None else np.asarray(gnss, np.float32), reference_route_id=self._ids[0],
            nav_route_id=self._ids[1], action=executed, expert_trajectory=executed, reward_terms=terms, done=done,
            time_s=reading.capture_time - self._first_capture), decision.extras())
        self._pending = None

    def end(self, *, terminal: bool, reason: str, meta: Mapping | None = None) -> None:
        """Ends the episode: its last step is ``done`` when ``terminal`` (the episode reached a
        terminal state), else the episode is ``truncated``; ``reason`` says how it ended. Returns
        once the episode is committed."""
        counts = dict(self._counts)
        self._jobs.put(functools.partial(self._end, terminal, reason, {**dict(meta or {}), **counts}))
        self._wait()

    def _end(self, terminal: bool, reason: str, meta: Mapping) -> None:
        if self._stream is None:
            return
        self._write_pending(None, done=terminal)
        self._stream.commit({**meta, "end": reason, "truncated": not terminal})
        self._stream = None

    def close(self) -> dict | None:
        """Waits for the writes, stops the writing thread, rebuilds the dataset's manifest over
        every committed episode that reads whole (None when there is none; one that does not is
        set aside, named in a warning and in the manifest's ``damaged``) and releases the
        folder; then raises a write that failed."""
        try:
            self._jobs.join()
            self._jobs.put(None)
            self._worker.join()
            manifest = self.writer.finalize(set_aside_damaged=True) if self.writer.committed_episodes() else None
        finally:
            self.lock.release()
        self._raise_failure()
        return manifest
