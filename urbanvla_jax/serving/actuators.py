"""What executes the robot loop's trajectories: the ``Actuator`` protocol, the watchdog every
command runs under, the built-in logging actuator and plug-ins found by entry point.

A command carries its expiry: ``command(trajectory, valid_for_s)`` must be executed for at most
``valid_for_s`` seconds after it arrives, after which the actuator stands still by itself unless
a newer command came (a motor controller's own timeout is the best place; ``Watchdog`` gives
any actuator the same in software, so a stalled loop stops the robot; a ``command`` call that
hangs holds that stop off too, and a killed process takes it along, which is why the controller's
own timeout is the one to count on). ``stop(reason)`` stands still at once.

Plug-ins: an installed package declares its actuator in its ``pyproject.toml``::

    [project.entry-points."urbanvla_jax.actuators"]
    my_base = "my_robot.drive:MyBaseActuator"

and ``deploy --robot cameras --actuator my_base [--actuator-option port=/dev/ttyACM0]`` builds it
as ``MyBaseActuator(port="/dev/ttyACM0")`` (options are strings). Only names that installed
packages declare in that group, and the built-in ``logging``, are accepted: nothing named on the
command line is imported by module path.
"""
from __future__ import annotations

import importlib.metadata
import json
import logging
import math
import sys
import threading
import time
from collections.abc import Callable, Mapping
from typing import Protocol

import numpy as np

ENTRY_POINT_GROUP = "urbanvla_jax.actuators"
log = logging.getLogger(__name__)


class Actuator(Protocol):
    def command(self, trajectory: np.ndarray, valid_for_s: float) -> None:
        """Execute an (N, 3) egocentric timed trajectory (x, y metres, yaw radians; waypoint i the
        pose i decisions ahead), already checked and clipped: reach waypoint 1 by the end of the
        decision (``sim.env.track_motion`` is the simulator's way; later waypoints say where the
        robot is headed), for at most ``valid_for_s`` seconds; then stand still unless commanded again."""

    def stop(self, reason: str) -> None:
        """Stand still (brakes on) now."""


class Watchdog:
    """Calls ``stop("command expired ...")`` once when a command's validity runs out before the
    next ``arm`` (or ``disarm``): a thread waiting on the deadline, on ``clock`` (monotonic)."""

    def __init__(self, stop: Callable[[str], None], clock: Callable[[], float] = time.monotonic):
        self._stop, self._clock = stop, clock
        self._deadline: float | None = None
        self._valid_for_s = 0.0
        self._changed = threading.Condition()
        self._closed = False
        self.expired = 0
        self._thread = threading.Thread(target=self._watch, daemon=True, name="actuator-watchdog")
        self._thread.start()

    def arm(self, valid_for_s: float) -> None:
        """A command arrived: stop unless another comes within ``valid_for_s`` seconds (finite,
        >= 0; anything else is a ValueError, so that no command runs without an expiry)."""
        if not (math.isfinite(valid_for_s) and valid_for_s >= 0):
            raise ValueError(f"valid_for_s: expected a finite number of seconds >= 0, got {valid_for_s}")
        with self._changed:
            self._deadline, self._valid_for_s = self._clock() + valid_for_s, valid_for_s
            self._changed.notify()

    def disarm(self) -> None:
        """The robot was stopped: nothing to expire."""
        with self._changed:
            self._deadline = None
            self._changed.notify()

    def close(self) -> None:
        """Ends the watching thread (nothing expires after)."""
        with self._changed:
            self._closed = True
            self._changed.notify()
        self._thread.join(5.0)

    @property
    def armed(self) -> bool:
        """A command is running and has not expired."""
        with self._changed:
            return self._deadline is not None

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def _watch(self) -> None:
        while True:
            with self._changed:
                while not self._closed and (self._deadline is None or self._deadline > self._clock()):
                    self._changed.wait(None if self._deadline is None else self._deadline - self._clock())
                if self._closed:
                    return
                self._deadline = None
                self.expired += 1
                reason = f"command expired: no new command within {self._valid_for_s:.2f} s"
            try:                            # outside the lock, so that a command may come meanwhile
                self._stop(reason)
            except Exception:               # the watchdog outlives a failing stop: it must fire next time too
                log.exception("actuator watchdog: stop(%r) failed", reason)


class Supervised:
    """An actuator behind a ``Watchdog``: each command arms it, each stop disarms it, and the
    calls are serialised (the watchdog stops from its own thread)."""

    def __init__(self, actuator: Actuator, clock: Callable[[], float] = time.monotonic):
        self.actuator = actuator
        self._lock = threading.RLock()
        self.watchdog = Watchdog(self._expire, clock)

    def _expire(self, reason: str) -> None:
        with self._lock:
            if not self.watchdog.armed:     # no command came since the expiry: stop (else the new one runs)
                self.actuator.stop(reason)

    def command(self, trajectory: np.ndarray, valid_for_s: float) -> None:
        """Executes the command under the watchdog; a dead watchdog (it cannot expire commands)
        stops the robot and raises instead."""
        with self._lock:
            if not self.watchdog.alive:
                self.actuator.stop("actuator watchdog is not running")
                raise RuntimeError("actuator watchdog is not running: refusing to command without an expiry")
            try:
                self.watchdog.arm(valid_for_s)
            except ValueError:
                self.actuator.stop("a command without a finite expiry")
                raise
            self.actuator.command(trajectory, valid_for_s)

    def stop(self, reason: str) -> None:
        with self._lock:
            self.watchdog.disarm()
            self.actuator.stop(reason)

    def close(self) -> None:
        self.watchdog.close()
        close = getattr(self.actuator, "close", None)
        if close is not None:
            close()


class LoggingActuator:
    """Prints one JSON line per command and stop (the ``--dry-run`` actuator and the default of
    ``--robot cameras``): ``{"command": [[x, y, yaw], ...], "valid_for_s": s}`` / ``{"stop": reason}``."""

    def __init__(self, stream=None):
        self.stream = stream

    def command(self, trajectory: np.ndarray, valid_for_s: float) -> None:
        self._print({"command": np.round(trajectory, 3).tolist(), "valid_for_s": round(float(valid_for_s), 3)})

    def stop(self, reason: str) -> None:
        self._print({"stop": reason})

    def _print(self, line: dict) -> None:
        print(json.dumps(line), file=self.stream or sys.stdout, flush=True)


BUILT_IN = {"logging": LoggingActuator}


def available() -> dict[str, importlib.metadata.EntryPoint | type]:
    """The actuators ``load`` accepts: the built-in ones and those installed packages declare in
    the ``urbanvla_jax.actuators`` entry-point group."""
    found: dict = {ep.name: ep for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}
    return {**found, **BUILT_IN}


def parse_options(pairs: list[str]) -> dict[str, str]:
    """``["port=/dev/ttyACM0", ...]`` -> ``{"port": "/dev/ttyACM0"}``; ValueError on a pair without ``=``."""
    options = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.isidentifier():
            raise ValueError(f"--actuator-option: expected KEY=VALUE with KEY a Python name, got {pair!r}")
        options[key] = value
    return options


def load(name: str, options: Mapping[str, str] | None = None) -> Actuator:
    """The actuator ``name`` (``available``), built with ``options`` as keyword arguments;
    ValueError naming the known ones for any other name."""
    known = available()
    if name not in known:
        raise ValueError(f"--actuator: unknown actuator {name!r}; installed: {sorted(known)} (a package adds one "
                         f"in the {ENTRY_POINT_GROUP!r} entry-point group)")
    factory = known[name]
    if isinstance(factory, importlib.metadata.EntryPoint):
        factory = factory.load()
    actuator = factory(**dict(options or {}))
    missing = [m for m in ("command", "stop") if not callable(getattr(actuator, m, None))]
    if missing:
        raise ValueError(f"--actuator {name!r}: {type(actuator).__name__} lacks {missing} "
                         f"(see serving.actuators.Actuator)")
    return actuator
