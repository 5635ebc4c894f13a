"""A light client of the policy server (``urbanvla_jax.serve``): numpy, msgpack and websockets only.

    client = PolicyClient("ws://gpu-box:8000", token=read_token("~/.urbanvla-token"), timeout_s=0.5)
    metadata = client.connect()          # image size, cameras, frames, decision rate, the model
    trajectory = client.infer({"images": ..., "gnss_pose": ..., "nav_route": ..., "nav_route_len": ...})

``infer`` sends one robot's observation (arrays with or without the leading batch axis of 1;
``turns`` and ``image_time`` too when present) and returns its (N, 3) trajectory (egocentric x,
y metres, yaw radians). Each call, connecting and reading the server's metadata included, is
bounded by one deadline of ``timeout_s`` from its start; a reply that comes later is
recognised by its id and dropped; sending is bounded by it too (a server that stops reading
fails the call at its deadline, and the connection is dropped). Each request names the last
reply received on its connection (``after``), so the server's camera history holds only frames
this client got answers for; ``connections`` counts the connections opened (a new one starts an
empty history on the server). A lost connection is re-opened on the next call, no sooner
than an exponentially growing back-off after the last failed attempt, so a robot loop never
blocks on a dead server: it gets a ``ConnectionError`` and stops. A server of another protocol
version is a ``ProtocolError``. ``RemotePolicy`` puts one client per episode behind the
``Policy`` protocol.
"""
from __future__ import annotations

import concurrent.futures
import contextlib
import itertools
import os
import socket
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from websockets.exceptions import InvalidStatus, WebSocketException
from websockets.sync.client import ClientConnection, connect

from urbanvla_jax.keys import (
    IMAGE_TIME_KEY,
    OBSERVATION_KEYS,
    OBSERVATION_NDIM,
    OPTIONAL_OBSERVATION_KEYS,
    TRAJECTORY_KIND,
    TURNS_KEY,
)
from urbanvla_jax.serving import wire
from urbanvla_jax.serving.wire import PROTOCOL

TOKEN_ENV = "URBANVLA_SERVE_TOKEN"      # where the server and ``remote:URL`` policies read the token


class ServerError(RuntimeError):
    """The server answered with an error; ``field`` names the offending field."""

    def __init__(self, message: str, field: str = ""):
        super().__init__(message)
        self.field = field


class RefusedError(ConnectionError):
    """The server will not serve this client as it is: trying again cannot help."""


class ProtocolError(RefusedError):
    """The server speaks another protocol version than this client (``wire.PROTOCOL``)."""


class UnauthorizedError(RefusedError):
    """The server refused the token (HTTP 401 / 403 on connecting)."""


def read_token(token_file: str | None) -> str | None:
    """The server's token: the stripped content of ``token_file`` when given, else
    ``$URBANVLA_SERVE_TOKEN``, else None (no token). A file that cannot be read, is empty or
    holds more than one word is a ``ValueError`` naming it."""
    if token_file is None:
        return os.environ.get(TOKEN_ENV, "").strip() or None
    try:
        token = Path(token_file).expanduser().read_text().strip()
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"token file {token_file}: cannot be read ({type(e).__name__}: {e})") from None
    if not token:
        raise ValueError(f"token file {token_file}: empty (expected the token)")
    if any(c.isspace() for c in token):
        raise ValueError(f"token file {token_file}: expected one token, got text with spaces or line breaks")
    return token


def observation_fields(observation) -> dict[str, np.ndarray]:
    """The fields of an observation (mapping keys, or attributes as the simulator's ``Observation``
    has them) as arrays: ``OBSERVATION_KEYS``, and those of ``OPTIONAL_OBSERVATION_KEYS`` present
    and not None. A missing field is a ``ValueError`` naming it."""
    get = observation.get if isinstance(observation, Mapping) else lambda k: getattr(observation, k, None)
    values = {k: get(k) for k in (*OBSERVATION_KEYS, *OPTIONAL_OBSERVATION_KEYS)}
    missing = [k for k in OBSERVATION_KEYS if values[k] is None]
    if missing:
        raise ValueError(f"observation: missing fields {missing} (expected {OBSERVATION_KEYS})")
    return {k: np.asarray(v) for k, v in values.items() if v is not None}


def robot_observation(*, images: np.ndarray, gnss_pose: np.ndarray, nav_route: np.ndarray, image_time: float,
                      turns=None) -> dict:
    """One robot's observation as the robot loop sends it, without the batch axis: images
    (C, H, W, 3) uint8, gnss_pose (3,) world metres / radians, nav_route (M, 2) world metres and
    its length, image_time (float64 seconds at which the images were captured) and, when given,
    the app's turns as (K, 3) rows (``keys.TURNS_KEY``)."""
    observation = {"images": images, "gnss_pose": np.asarray(gnss_pose, np.float64),
                   "nav_route": np.asarray(nav_route, np.float64), "nav_route_len": np.int32(len(nav_route)),
                   IMAGE_TIME_KEY: np.float64(image_time)}
    if turns is not None:
        observation[TURNS_KEY] = np.asarray(turns, np.float64)
    return observation


def with_batch_axis(observation: Mapping) -> dict:
    """One robot's observation with the leading batch axis of 1 added to each field of
    ``OBSERVATION_NDIM`` given without it (a number or array of that field's own dimensions);
    everything else as it is."""
    def batched(key, value):
        number = isinstance(value, (np.ndarray, np.generic, int, float)) and not isinstance(value, bool)
        return np.asarray(value)[None] if number and np.ndim(value) == OBSERVATION_NDIM.get(key) else value

    return {k: batched(k, v) for k, v in observation.items()}


class PolicyClient:
    """One robot's connection to a policy server.

    Args:
      url: ``ws://host:port``.
      token: bearer token the server requires, or None (see ``read_token``).
      timeout_s: bound on each ``infer`` / ``reset`` / ``connect``, from the call's start to its
        reply, connecting and the server's metadata included.
      backoff_s: (first, longest) wait between reconnection attempts, seconds.
      max_message_bytes: largest reply accepted.
    """

    def __init__(self, url: str, *, token: str | None = None, timeout_s: float = 1.0,
                 backoff_s: tuple[float, float] = (0.1, 2.0), max_message_bytes: int = 16 << 20):
        if timeout_s <= 0 or not 0 < backoff_s[0] <= backoff_s[1]:
            raise ValueError(f"timeout_s > 0 and 0 < backoff_s[0] <= backoff_s[1] expected, "
                             f"got {timeout_s}, {backoff_s}")
        self.url, self.token, self.timeout_s = url, token, timeout_s
        self.backoff_s, self.max_message_bytes = backoff_s, max_message_bytes
        self.metadata: dict | None = None
        self.last_timings: dict | None = None      # the server's stages of the last reply, ms
        self.last_batch: int | None = None         # requests stacked with the last one
        self.last_history_restarted = False        # the server's history restarted at the last reply
        self.connections = 0                       # connections opened so far
        self._after: int | None = None             # the id of the last reply on this connection
        self._connection: ClientConnection | None = None
        self._sender = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="send")
        self._open = contextlib.ExitStack()
        self._ids = itertools.count()
        self._failures = 0
        self._next_attempt = 0.0

    # ------------------------------------------------------------------ connection

    def connect(self, deadline: float | None = None) -> dict:
        """The server's metadata (its ``"type": "metadata"`` message: protocol, policy, model,
        input_spec, cameras, image size, ...), connecting first when not connected, by
        ``deadline`` (``time.monotonic()`` seconds; default ``timeout_s`` from now). Raises
        ``ConnectionError``: ``ProtocolError`` for another protocol version, ``UnauthorizedError``
        for a refused token."""
        self._connect(time.monotonic() + self.timeout_s if deadline is None else deadline)
        return self.metadata

    def _connect(self, deadline: float) -> ClientConnection:
        """The open connection, opened (and its metadata read and checked) by ``deadline``
        (``time.monotonic()``) when there is none."""
        if self._connection is not None:
            return self._connection
        now = time.monotonic()
        if now < self._next_attempt:
            raise ConnectionError(f"{self.url}: not connected (next attempt in {self._next_attempt - now:.2f} s)")
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else None
        try:
            connection = self._open.enter_context(connect(
                self.url, additional_headers=headers, open_timeout=max(deadline - now, 1e-3),
                max_size=self.max_message_bytes, compression=None, proxy=None, close_timeout=self.timeout_s))
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError(f"no metadata within {self.timeout_s} s")
            metadata = wire.unpack(connection.recv(timeout=remaining))
        except InvalidStatus as e:
            self._failed()
            if e.response.status_code in (401, 403):
                raise UnauthorizedError(f"{self.url}: the server refused the token (HTTP {e.response.status_code}); "
                                   f"check --token-file or ${TOKEN_ENV}") from None
            raise ConnectionError(f"{self.url}: cannot connect ({type(e).__name__}: {e})") from None
        except (OSError, TimeoutError, WebSocketException, wire.WireError) as e:
            self._failed()
            raise ConnectionError(f"{self.url}: cannot connect ({type(e).__name__}: {e})") from None
        if not isinstance(metadata, dict) or metadata.get("type") != "metadata":
            self._failed()
            raise ConnectionError(f"{self.url}: the server did not introduce itself with metadata")
        if metadata.get("protocol") != PROTOCOL:
            self._failed()
            raise ProtocolError(f"{self.url}: the server speaks protocol {metadata.get('protocol')!r}, this client "
                                f"protocol {PROTOCOL} (install the same urbanvla_jax version on both sides)")
        kind = (metadata.get("input_spec") or {}).get("trajectory_kind")
        if kind != TRAJECTORY_KIND:
            self._failed()
            raise RefusedError(f"{self.url}: the server's policy gives trajectories of kind {kind!r} "
                               f"(input_spec.trajectory_kind), this client executes {TRAJECTORY_KIND!r} ones "
                               "(waypoint i the pose i decisions ahead)")
        self._connection, self.metadata, self._failures = connection, metadata, 0
        self.connections, self._after = self.connections + 1, None
        return connection

    def _failed(self) -> None:
        self._drop()
        first, longest = self.backoff_s
        self._next_attempt = time.monotonic() + min(first * 2 ** self._failures, longest)
        self._failures += 1

    def _drop(self) -> None:
        try:
            self._open.close()
        except (OSError, WebSocketException):
            pass
        self._connection, self.metadata = None, None

    def close(self) -> None:
        """Closes the connection (the next call opens a new one)."""
        self._drop()

    def _send(self, connection: ClientConnection, data: bytes, deadline: float) -> None:
        """Sends ``data`` by ``deadline``; a send still blocked then (the server stopped reading
        and the socket's buffers are full) shuts the socket, which ends it, and is a timeout."""
        sending = self._sender.submit(connection.send, data)
        try:
            sending.result(timeout=max(deadline - time.monotonic(), 0.0))
        except concurrent.futures.TimeoutError:
            with contextlib.suppress(OSError):
                connection.socket.shutdown(socket.SHUT_RDWR)
            sending.exception()                    # returns once the shut socket ended the send
            self._failed()
            raise TimeoutError(f"{self.url}: the server took no request within the deadline (it stopped "
                               "reading)") from None

    # ------------------------------------------------------------------ calls

    def _call(self, message: dict, deadline: float | None = None) -> dict:
        """The reply to ``message`` (an envelope without id and protocol), all of it by
        ``deadline`` (default ``timeout_s`` from now); an infer request carries what is left of
        that as its ``timeout_ms``."""
        deadline = time.monotonic() + self.timeout_s if deadline is None else deadline
        connection = self._connect(deadline)
        request_id = next(self._ids)
        request = {**message, "id": request_id, "protocol": PROTOCOL}
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError(f"{self.url}: connecting took all the time there was")
        if message["type"] == "infer":
            request["timeout_ms"], request["after"] = 1e3 * left, self._after
        try:
            self._send(connection, wire.pack(request), deadline)
            while True:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(f"{self.url}: no reply in time")
                try:
                    reply = wire.unpack(connection.recv(timeout=remaining))
                except TimeoutError:
                    raise TimeoutError(f"{self.url}: no reply in time") from None
                if isinstance(reply, dict) and reply.get("id") == request_id:
                    break                          # an older id: a late reply to a timed-out call
        except TimeoutError:
            raise
        except (OSError, WebSocketException, wire.WireError) as e:
            self._failed()
            raise ConnectionError(f"{self.url}: connection lost ({type(e).__name__}: {e})") from None
        if reply.get("type") == "error":
            raise ServerError(reply.get("message", "error"), reply.get("field", ""))
        self._after = request_id if reply.get("type") == "trajectory" else None
        return reply

    def infer(self, observation, deadline: float | None = None) -> np.ndarray:
        """(N, 3) float32 trajectory for one robot's observation (``observation_fields``: those of
        ``OBSERVATION_KEYS`` and the ``OPTIONAL_OBSERVATION_KEYS`` present), by ``deadline``
        (``time.monotonic()`` seconds; default ``timeout_s`` from now). A reply whose trajectory
        is not an array of numbers is a ``ServerError``; its shape and values are the caller's
        to check."""
        batched = with_batch_axis(observation_fields(observation))
        reply = self._call({"type": "infer", "observation": batched}, deadline)
        self.last_timings, self.last_batch = reply.get("timings_ms"), reply.get("batch")
        self.last_history_restarted = bool(reply.get("history_restarted", False))
        trajectory = reply.get("trajectory")
        if not isinstance(trajectory, np.ndarray) or trajectory.dtype.kind not in "iuf":
            raise ServerError(f"trajectory: expected an array of numbers in the reply, got "
                              f"{type(trajectory).__name__} {getattr(trajectory, 'dtype', '')}", "trajectory")
        return trajectory.astype(np.float32)

    def reset(self) -> None:
        """A new episode: the server forgets this robot's camera history."""
        self._call({"type": "reset"})


class RemotePolicy:
    """The ``Policy`` protocol over a server: one connection (one robot) per episode slot, all
    slots asking at once (so the server can batch them)."""

    def __init__(self, url: str, **client_options):
        self.url, self.client_options = url, client_options
        self.clients: list[PolicyClient] = []
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None

    def reset(self, batch_size: int) -> None:
        while len(self.clients) < batch_size:
            self.clients.append(PolicyClient(self.url, **self.client_options))
        self._pool = self._pool or concurrent.futures.ThreadPoolExecutor(16, thread_name_prefix="robot")
        list(self._pool.map(PolicyClient.reset, self.clients[:batch_size]))

    def __call__(self, observation) -> np.ndarray:
        """(B, N, 3) trajectories: slot b's observation sent by its client (``observation_fields``:
        those of ``OBSERVATION_KEYS`` and the ``OPTIONAL_OBSERVATION_KEYS`` present)."""
        arrays = observation_fields(observation)
        slots = range(len(arrays["images"]))
        return np.stack(list(self._pool.map(
            lambda b: self.clients[b].infer({k: v[b] for k, v in arrays.items()}), slots)))

    def close(self) -> None:
        for client in self.clients:
            client.close()
        if self._pool is not None:
            self._pool.shutdown()
