"""A light client of the policy server (``urbanvla_jax.serve``): numpy, msgpack and websockets only.

    client = PolicyClient("ws://gpu-box:8000", token="...", timeout_s=0.5)
    trajectory = client.infer({"images": ..., "gnss_pose": ..., "nav_route": ..., "nav_route_len": ...})

``infer`` sends one robot's observation (arrays with or without the leading batch axis of 1)
and returns its (N, 3) trajectory (egocentric x, y metres, yaw radians). Each call is bounded by
``timeout_s``; a reply that comes later is recognised by its id and dropped. A lost connection
is re-opened on the next call, no sooner than an exponentially growing back-off after the last
failed attempt, so a robot loop never blocks on a dead server: it gets a ``ConnectionError`` and
stops. ``RemotePolicy`` puts one client per episode behind the ``Policy`` protocol.
"""
from __future__ import annotations

import concurrent.futures
import contextlib
import itertools
import time

import numpy as np
from websockets.exceptions import WebSocketException
from websockets.sync.client import ClientConnection, connect

from urbanvla_jax.keys import OBSERVATION_KEYS, OBSERVATION_NDIM, TURNS_KEY
from urbanvla_jax.serving import wire

TOKEN_ENV = "URBANVLA_SERVE_TOKEN"      # where the server and ``remote:URL`` policies read the token


class ServerError(RuntimeError):
    """The server answered with an error; ``field`` names the offending field."""

    def __init__(self, message: str, field: str = ""):
        super().__init__(message)
        self.field = field


class PolicyClient:
    """One robot's connection to a policy server.

    Args:
      url: ``ws://host:port``.
      token: bearer token the server requires, or None.
      timeout_s: bound on each ``infer`` / ``reset`` round trip (and on connecting).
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
        self._connection: ClientConnection | None = None
        self._open = contextlib.ExitStack()
        self._ids = itertools.count()
        self._failures = 0
        self._next_attempt = 0.0

    # ------------------------------------------------------------------ connection

    def _connect(self) -> ClientConnection:
        if self._connection is not None:
            return self._connection
        now = time.monotonic()
        if now < self._next_attempt:
            raise ConnectionError(f"{self.url}: not connected (next attempt in {self._next_attempt - now:.2f} s)")
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else None
        try:
            connection = self._open.enter_context(connect(
                self.url, additional_headers=headers, open_timeout=self.timeout_s, max_size=self.max_message_bytes,
                compression=None, proxy=None))
            metadata = wire.unpack(connection.recv(timeout=self.timeout_s))
        except (OSError, TimeoutError, WebSocketException, wire.WireError) as e:
            self._failed()
            raise ConnectionError(f"{self.url}: cannot connect ({type(e).__name__}: {e})") from None
        if not isinstance(metadata, dict) or metadata.get("type") != "metadata":
            self._failed()
            raise ConnectionError(f"{self.url}: the server did not introduce itself with metadata")
        self._connection, self.metadata, self._failures = connection, metadata, 0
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
        self._connection = None

    def close(self) -> None:
        self._drop()

    # ------------------------------------------------------------------ calls

    def _call(self, message: dict) -> dict:
        connection = self._connect()
        request_id = next(self._ids)
        deadline = time.monotonic() + self.timeout_s
        try:
            connection.send(wire.pack({**message, "id": request_id}))
            while True:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(f"{self.url}: no reply within {self.timeout_s} s")
                reply = wire.unpack(connection.recv(timeout=remaining))
                if isinstance(reply, dict) and reply.get("id") == request_id:
                    break                          # an older id: a late reply to a timed-out call
        except TimeoutError:
            raise
        except (OSError, WebSocketException, wire.WireError) as e:
            self._failed()
            raise ConnectionError(f"{self.url}: connection lost ({type(e).__name__}: {e})") from None
        if reply.get("type") == "error":
            raise ServerError(reply.get("message", "error"), reply.get("field", ""))
        return reply

    def infer(self, observation: dict) -> np.ndarray:
        """(N, 3) float32 trajectory for one robot's observation (fields ``OBSERVATION_KEYS``)."""
        missing = [k for k in OBSERVATION_KEYS if k not in observation]
        if missing:
            raise ValueError(f"observation: missing fields {missing} (expected {OBSERVATION_KEYS})")
        keys = OBSERVATION_KEYS + ((TURNS_KEY,) if observation.get(TURNS_KEY) is not None else ())
        batched = {k: _batched(k, np.asarray(observation[k])) for k in keys}
        reply = self._call({"type": "infer", "observation": batched, "timeout_ms": 1e3 * self.timeout_s})
        self.last_timings, self.last_batch = reply.get("timings_ms"), reply.get("batch")
        return np.asarray(reply["trajectory"], np.float32)

    def reset(self) -> None:
        """A new episode: the server forgets this robot's camera history."""
        self._call({"type": "reset"})


def _batched(key: str, value: np.ndarray) -> np.ndarray:
    """The field with its leading batch axis of 1 (added when absent)."""
    return value[None] if value.ndim == OBSERVATION_NDIM[key] else value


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
        """(B, N, 3) trajectories: slot b's observation sent by its client (the fields
        ``OBSERVATION_KEYS`` and ``turns`` when present, as attributes or mapping keys)."""
        get = observation.get if isinstance(observation, dict) else lambda k: getattr(observation, k, None)
        arrays = {k: np.asarray(get(k)) for k in (*OBSERVATION_KEYS, TURNS_KEY) if get(k) is not None}
        slots = range(len(arrays["images"]))
        return np.stack(list(self._pool.map(
            lambda b: self.clients[b].infer({k: v[b] for k, v in arrays.items()}), slots)))

    def close(self) -> None:
        for client in self.clients:
            client.close()
        if self._pool is not None:
            self._pool.shutdown()
