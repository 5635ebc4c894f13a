"""The robot's sensors for the drive loop: cameras through OpenCV and GNSS from NMEA.

Every reading is stamped on the loop's clock (seconds, ``time.monotonic`` on a robot) when it
arrived, so the loop can refuse what is too old. World frame: the route's ENU frame (x east,
y north, metres), yaw radians counter-clockwise from east.
"""
from __future__ import annotations

import bisect
import dataclasses
import math
import threading
from pathlib import Path

import cv2
import numpy as np

from urbanvla_jax.route import geo


@dataclasses.dataclass
class Reading:
    """What the sensors give for one decision.

    images: (C, H, W, 3) uint8 at the cameras' native resolution, or None when a camera gave
      nothing yet; image_stamps (C,) seconds on the loop's clock at which each frame arrived.
    gnss_pose: (3,) world x, y metres and yaw radians (yaw NaN while the heading is unknown), or
      None without a fix; gnss_stamp the fix's arrival time, heading_stamp the heading's (loop
      clock; None: as old as the fix).
    route: (M, 2) world metres; turns: the app's turns (``roadbook.Turn``), or None.
    image_time: when the frames were captured on the robot's own clock, where that is not the
      loop's (a simulator's time); None: ``capture_s``.
    """
    images: np.ndarray | None
    image_stamps: np.ndarray
    gnss_pose: np.ndarray | None
    gnss_stamp: float
    route: np.ndarray
    turns: list | None = None
    image_time: float | None = None
    heading_stamp: float | None = None

    @property
    def capture_s(self) -> float:
        """When the oldest of the frames arrived (loop clock): a decision is as old as that."""
        return float(np.min(self.image_stamps)) if len(self.image_stamps) else -math.inf

    @property
    def capture_time(self) -> float:
        """The frames' capture time the policy is told and the recording keeps (seconds)."""
        return self.capture_s if self.image_time is None else float(self.image_time)


class OpenCVCamera:
    """One camera: an OpenCV device index, a video file or a stream URL, read in its own thread
    (the newest frame and the loop-clock time it arrived). A video file plays at its frame rate,
    as a camera would deliver it; at its end the frames age and the loop stops the robot."""

    def __init__(self, source: str, clock):
        self.source = source
        self.capture = cv2.VideoCapture(int(source) if source.isdigit() else source)
        if not self.capture.isOpened():
            raise ValueError(f"cameras: cannot open {source!r}")
        fps = self.capture.get(cv2.CAP_PROP_FPS) if Path(source).is_file() else 0.0
        self.frame_period_s = 1.0 / fps if fps > 0 else 0.0
        self.clock, self.frame, self.stamp = clock, None, -math.inf
        self._lock, self._closed = threading.Lock(), threading.Event()
        self._thread = threading.Thread(target=self._grab, daemon=True, name=f"camera-{source}")
        self._thread.start()

    def _grab(self) -> None:
        while not self._closed.is_set():
            ok, bgr = self.capture.read()
            if not ok:
                break
            with self._lock:
                self.frame, self.stamp = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), self.clock()
            self._closed.wait(self.frame_period_s)
        self.capture.release()

    def close(self) -> None:
        """Stops reading and releases the device or file."""
        self._closed.set()
        self._thread.join(5.0)

    def latest(self) -> tuple[np.ndarray | None, float]:
        """(the newest frame (H, W, 3) uint8 RGB or None, the loop-clock time it arrived)."""
        with self._lock:
            return self.frame, self.stamp


def stack_frames(frames: list[np.ndarray]) -> np.ndarray:
    """(C, H, W, 3) uint8 of the cameras' newest frames, each at its native size when all agree,
    else each resized (area) to the first camera's."""
    h, w = frames[0].shape[:2]
    return np.stack([f if f.shape[:2] == (h, w) else cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA)
                     for f in frames])


class NmeaGnss:
    """GNSS poses from NMEA sentences: a log file (replayed on the loop's clock from its first fix's
    UTC time) or a serial device (read in a thread, stamped on arrival).

    Heading, newest first: an HDT sentence (a compass or dual-antenna receiver), or the course
    over ground of an RMC fix moving at ``min_speed_mps`` or faster; before either, the user's
    ``initial_heading_deg`` (degrees clockwise from north) if given. Otherwise the heading is
    unknown and the pose's yaw is NaN: a robot standing still reports a course (271 degrees,
    say) that says nothing of where it faces, and the loop must not drive on it. Each heading is
    as old as what gave it (the HDT sentence's arrival, the moving fix's, the start of the drive
    for ``initial_heading_deg``): the loop refuses one that is too old.

    A replayed log places each fix by its UTC time of day (a log crossing midnight goes on into
    the next day); a fix without a time cannot be placed and is skipped, and a log without any
    timed fix is refused.
    """

    def __init__(self, path: str, origin: geo.Origin, clock, *, replay: bool, min_speed_mps: float = 0.3,
                 initial_heading_deg: float | None = None):
        self.origin, self.clock, self.min_speed_mps = origin, clock, min_speed_mps
        self.initial_heading = None if initial_heading_deg is None else (clock(), initial_heading_deg)
        self.fixes: list[tuple[float, geo.Fix]] = []
        self.headings: list[tuple[float, float]] = []       # (stamp, degrees CW from north)
        self.untimed_fixes = 0
        self._lock = threading.Lock()
        if replay:
            lines = Path(path).read_text(errors="replace").splitlines()
            self._replay(lines, clock())
            if not self.fixes:
                why = (f"its {self.untimed_fixes} fixes carry no UTC time, which a replay needs to place them"
                       if self.untimed_fixes else "expected GGA or RMC sentences with a fix")
                raise ValueError(f"gnss: no usable fix in {path}: {why}")
        else:
            threading.Thread(target=self._read, args=(path,), daemon=True, name="gnss").start()

    def _replay(self, lines: list[str], start: float) -> None:
        t0, last, day, previous = None, None, 0.0, None
        for line in lines:
            fix, heading = geo.parse_sentence(line)
            if fix is not None and not math.isfinite(fix.time_s):
                self.untimed_fixes += 1
            elif fix is not None:
                if previous is not None and fix.time_s < previous - 43_200.0:     # past midnight
                    day += 86_400.0
                previous = fix.time_s
                t0 = fix.time_s + day if t0 is None else t0
                last = start + (fix.time_s + day - t0)
                self.fixes.append((last, fix))
            elif heading is not None and last is not None:     # a heading is as old as the fix before it
                self.headings.append((last, heading))

    def _read(self, path: str) -> None:
        with open(path, errors="replace") as stream:
            for line in stream:
                fix, heading = geo.parse_sentence(line)
                with self._lock:
                    if fix is not None:
                        self.fixes.append((self.clock(), fix))
                    elif heading is not None:
                        self.headings.append((self.clock(), heading))

    def _heading(self, now: float, fixes: int) -> tuple[float, float] | None:
        """(stamp, degrees CW from north) of the newest heading at ``now`` among the first
        ``fixes`` fixes, the compass's and the initial one; None without any."""
        compass = bisect.bisect_right(self.headings, now + 1e-9, key=lambda th: th[0])
        newest = [self.headings[compass - 1]] if compass else []
        for i in range(fixes - 1, -1, -1):
            t, f = self.fixes[i]
            if f.course_deg is not None and (f.speed_mps or 0.0) >= self.min_speed_mps:
                newest.append((t, f.course_deg))
                break
        if self.initial_heading is not None:
            newest.append(self.initial_heading)
        return max(newest, key=lambda th: th[0]) if newest else None

    def latest(self, now: float) -> tuple[np.ndarray | None, float, float]:
        """(pose (3,) ENU, yaw NaN while the heading is unknown; the fix's stamp; the heading's
        stamp, -inf when unknown) of the newest fix at ``now``; (None, -inf, -inf) before any."""
        with self._lock:
            seen = bisect.bisect_right(self.fixes, now + 1e-9, key=lambda tf: tf[0])
            if not seen:
                return None, -math.inf, -math.inf
            heading = self._heading(now, seen)
            stamp, fix = self.fixes[seen - 1]
        yaw, heading_stamp = (math.nan, -math.inf) if heading is None else (geo.course_to_yaw(heading[1]), heading[0])
        xy = geo.to_enu(fix.lat_deg, fix.lon_deg, fix.alt_m, self.origin)
        return np.array([xy[0], xy[1], yaw]), stamp, heading_stamp
