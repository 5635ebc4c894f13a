"""``python -m urbanvla_jax.serve``: a policy behind a websocket, for robots that drive remotely.

    python -m urbanvla_jax.serve --policy bundle:DIR|checkpoint:RUN [--host 127.0.0.1] [--port 8000] \\
        [--token-file PATH | env URBANVLA_SERVE_TOKEN] [--max-batch 8] [--batch-wait-ms 5] \\
        [--max-message-mb 16] [--no-example-check]

Protocol 2 (messages in ``serving.wire``: msgpack with raw numpy arrays, openpi's layout). A
connection is one robot, with its own camera history. On connect the server sends
``{"type": "metadata", "protocol": 2, ...}``: the policy's name, the model it runs (``model``:
``{"kind": "bundle", "path", "bundle_sha256", "step", "run", "sha256"}`` or ``{"kind":
"checkpoint", "run", "step", "sha256"}``; ``sha256`` is its content digest, what a robot checks
it drives on), the input spec (``input_spec``), camera azimuths, image size, frames, stride,
decision rate, waypoints. Then each request gets one reply:

    {"type": "infer", "id": ID, "protocol": 2, "timeout_ms": T (optional: drop the request if
     not computed by then), "after": ID of the last reply received, nil before any (optional),
     "observation": {images (1, C, H, W, 3) uint8, gnss_pose (1, 3), nav_route (1, M, 2),
     nav_route_len (1,), turns (1, K, 3) and image_time (1,) optional}}
     ->  {"type": "trajectory", "id": ID, "trajectory": (N, 3) float32 (egocentric x, y metres,
     yaw radians), "batch": k, "history_restarted": bool, "timings_ms": {decode, inputs, queue,
     compute, encode}}
    {"type": "reset", "id": ID, "protocol": 2}  ->  {"type": "reset", "id": ID}     (a new episode)

A request of another ``protocol`` (or none) gets an error naming both versions. openpi's
clients (``openpi_client.websocket_client_policy``) work unchanged: a map without ``type`` is
the observation itself (the fields above, with or without the batch axis of 1), answered with
``{"actions": (N, 3), "trajectory": (N, 3), "batch", "server_timing": {"infer_ms"},
"timings_ms"}``, and its errors are a text frame naming the field, as openpi's server sends them.

A request that is malformed or of the wrong shape gets ``{"type": "error", "id", "field", "message"}``
(a text frame for an openpi-style one) and the connection goes on; other robots never notice. A
request answered with an error (or dropped) leaves the connection's camera history as it was:
only frames of requests answered with a trajectory are in it, and with ``after`` only those of
replies the robot received (``Histories``; ``history_restarted``: ``after`` named a reply too
old to be kept, so the history starts again from this request's frames). A request with another
message of its robot waiting behind it is dropped (the robot gave up on it; ``timeout_ms`` counts
from when the server reads a request, so after a stall of the server it cannot tell). A message over
``--max-message-mb`` closes that connection only (websocket code 1009). Requests from several
robots that arrive together are stacked into one call of the compiled act (up to
``--max-batch``, waiting at most ``--batch-wait-ms`` for company), padded to the next power of
two so that only log2(max batch) programs exist, each compiled before the server accepts its
first robot; inputs are built and the act runs in worker threads, so the event loop only moves
bytes. With a token (the content of ``--token-file``, else ``$URBANVLA_SERVE_TOKEN``) a client
must send ``Authorization: Bearer <token>`` (or openpi's ``Api-Key <token>``); ``GET /healthz``
answers 200 without one. The server binds to localhost unless ``--host`` says otherwise.
"""
from __future__ import annotations

import argparse
import asyncio
import collections
import concurrent.futures
import dataclasses
import hmac
import http
import logging
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from urbanvla_jax import cli
from urbanvla_jax.policy import registry, transforms
from urbanvla_jax.policy.runtime import RuntimePolicy
from urbanvla_jax.policy.transforms import CameraHistory
from urbanvla_jax.serving import wire
from urbanvla_jax.serving.client import TOKEN_ENV, read_token, with_batch_axis
from urbanvla_jax.serving.wire import PROTOCOL

log = logging.getLogger(__name__)
HEALTH_PATH = "/healthz"                 # answered 200 "OK" without a token, as openpi's server does
AUTH_SCHEMES = ("bearer", "api-key")     # ours, and openpi's clients' ``Api-Key <key>``
INBOX_SIZE = 4                           # messages read ahead per connection (to see superseded requests)
KEPT_HISTORIES = 8                       # camera histories kept per robot, by the id of the reply they follow
LATEST = object()                        # a request without ``after``: its frames follow the last answered one


@dataclasses.dataclass
class _Request:
    inputs: dict
    future: asyncio.Future
    queued: float
    deadline: float          # perf_counter time after which the robot no longer waits
    superseded: Callable[[], bool]    # the robot sent a newer request: it gave up on this one


class Histories:
    """One robot's camera histories: the one after each of its last ``keep`` answered requests, by
    request id, and the latest. A request of this server's own client names the reply it follows
    (``after``: the id of the last reply the robot received; None: none since the episode's start)
    and its frames go onto that history, so a reply the robot gave up on leaves none of its frames
    in what follows. A request without ``after`` (openpi's clients) follows the latest answered."""

    def __init__(self, spec, keep: int = KEPT_HISTORIES):
        self.spec, self.keep = spec, keep
        self.reset()

    def reset(self) -> None:
        """A new episode: every history forgotten."""
        self.empty = CameraHistory(self.spec)
        self.empty.reset(1)
        self.latest, self.by_id = self.empty, collections.OrderedDict()

    def base(self, after) -> tuple[CameraHistory, bool]:
        """(the history a request's frames go onto, whether it restarts empty because ``after``
        names a reply no longer kept)."""
        if after is LATEST:
            return self.latest, False
        if after is None:
            return self.empty, False
        if isinstance(after, bool) or not isinstance(after, int):
            raise wire.WireError(f"after: expected the id (an integer) of the last reply the robot received, or "
                                 f"nil before any, got {after!r}", "after")
        if after in self.by_id:
            return self.by_id[after], False
        return self.empty, True

    def answered(self, request_id, history: CameraHistory) -> None:
        """The request ``request_id`` was answered: ``history`` (with its frames) is the latest."""
        self.latest = history
        if isinstance(request_id, int) and not isinstance(request_id, bool):
            self.by_id[request_id] = history
            while len(self.by_id) > self.keep:
                self.by_id.popitem(last=False)


async def _read_into(connection: ServerConnection, inbox: asyncio.Queue) -> None:
    """Puts each message of ``connection`` into ``inbox`` (waiting while it is full, so that the
    websocket's own flow control holds), then None when the connection closes."""
    try:
        async for message in connection:
            await inbox.put(message)
    except ConnectionClosed:
        pass
    finally:
        await inbox.put(None)


class PolicyServer:
    """Serves ``policy`` (a learned ``RuntimePolicy``: checkpoint or bundle) over websockets.

    Args:
      policy: the policy; its ``spec`` and ``tokenizer`` build each robot's inputs, its ``run``
        (batch padding / splitting included) computes stacked batches.
      name: the policy spec, reported in the metadata.
      host, port: where to listen (port 0: any free port, see ``port`` once started).
      token: the token clients must send (``authorized``), or None.
      max_batch: most requests stacked into one compiled call.
      batch_wait_s: longest a request waits for others to join its batch.
      max_message_bytes: largest accepted message.
    """

    def __init__(self, policy: RuntimePolicy, *, name: str = "", host: str = "127.0.0.1", port: int = 8000,
                 token: str | None = None, max_batch: int = 8, batch_wait_s: float = 0.005,
                 max_message_bytes: int = 16 << 20):
        if max_batch < 1 or batch_wait_s < 0 or max_message_bytes < 1:
            raise ValueError(f"max_batch >= 1, batch_wait_s >= 0, max_message_bytes >= 1 expected, got "
                             f"{max_batch}, {batch_wait_s}, {max_message_bytes}")
        self.policy, self.name, self.host, self.port = policy, name, host, port
        self.token, self.max_batch, self.batch_wait_s = token, max_batch, batch_wait_s
        self.max_message_bytes = max_message_bytes
        self._compute = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="act")
        self._inputs = concurrent.futures.ThreadPoolExecutor(2, thread_name_prefix="inputs")
        self._queue: asyncio.Queue | None = None
        self._server = None
        self._started = threading.Event()
        self.batch_sizes: list[int] = []

    def buckets(self) -> list[int]:
        """The batch sizes the act is called with: powers of two up to ``max_batch`` (and it)."""
        sizes = [1 << i for i in range(self.max_batch.bit_length()) if 1 << i < self.max_batch]
        return sizes + [self.max_batch]

    def warm_up(self) -> None:
        """Compiles the act for every bucket (on blank inputs), so no robot waits for a compile."""
        shapes = self.policy.spec.input_shapes(1)
        blank = {k: np.zeros(shape, dtype) for k, (shape, dtype) in shapes.items()}
        for size in self.buckets():
            self.policy.run({k: np.repeat(v, size, axis=0) for k, v in blank.items()})

    def metadata(self) -> dict:
        """The first message of every connection (module doc)."""
        spec = self.policy.spec
        return {"type": "metadata", "protocol": PROTOCOL, "policy": self.name, "model": dict(self.policy.source),
                "input_spec": spec.to_dict(), "azimuths": list(spec.azimuths), "cameras": len(spec.azimuths),
                "image_size": list(spec.image_size), "frames": spec.num_frames, "frame_stride": spec.frame_stride,
                "decision_hz": 1.0 / spec.decision_dt_s, "num_waypoints": spec.num_waypoints,
                "max_batch": self.max_batch}

    # ------------------------------------------------------------------ connections

    def _process_request(self, connection: ServerConnection, request):
        """The health check, and the token check of every other request (None: go on)."""
        if request.path == HEALTH_PATH:
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.token is None or authorized(request.headers.get("Authorization", ""), self.token):
            return None
        return connection.respond(http.HTTPStatus.UNAUTHORIZED,
                                  "a valid 'Authorization: Bearer <token>' (or 'Api-Key <token>') is required\n")

    async def _handle(self, connection: ServerConnection) -> None:
        histories = Histories(self.policy.spec)
        inbox: asyncio.Queue = asyncio.Queue(INBOX_SIZE)
        reader = asyncio.create_task(_read_into(connection, inbox))
        try:
            await connection.send(wire.pack(self.metadata()))
            while (message := await inbox.get()) is not None:
                await asyncio.sleep(0)               # let the reader queue what already arrived
                reply = await self._reply(message, histories, superseded=lambda: not inbox.empty())
                await connection.send(reply)
        except ConnectionClosed:
            log.info("a robot left mid-request (%s)", connection.remote_address)
        finally:
            reader.cancel()

    async def _reply(self, message, histories: Histories, superseded=lambda: False) -> bytes | str:
        """The reply frame to one message: msgpack bytes, or the text of an openpi-style
        request's error (module doc). ``superseded()``: another message of the robot is waiting
        behind this one (a robot sends its next request only once it got or gave up on a reply)."""
        start = time.perf_counter()
        request_id, bare = None, False
        try:
            request = wire.unpack(message)
            if not isinstance(request, dict):
                raise wire.WireError("expected a map: a request with type 'infer' or 'reset', or an observation",
                                     "type")
            bare = "type" not in request
            if not bare:
                request_id = request.get("id")
                check_envelope(request)
                if request["type"] == "reset":
                    histories.reset()
                    return wire.pack({"type": "reset", "id": request_id})
            observation = request if bare else request.get("observation")
            if not isinstance(observation, dict):
                raise wire.WireError("expected a map of arrays", "observation")
            deadline = float("inf") if bare else _deadline(start, request.get("timeout_ms"))
            base, restarted = histories.base(request.get("after", LATEST) if not bare else LATEST)
            decoded = time.perf_counter()
            trajectory, batch, stages, after = await self._infer(base, with_batch_axis(observation), deadline,
                                                                 superseded)
            histories.answered(request_id, after)  # only a request answered with a trajectory is history
            body = ({"actions": trajectory, "trajectory": trajectory, "batch": batch,
                     "server_timing": {"infer_ms": round(1e3 * sum(stages.values()), 3)}} if bare
                    else {"type": "trajectory", "id": request_id, "trajectory": trajectory, "batch": batch,
                          "history_restarted": restarted})
            encode_start = time.perf_counter()
            wire.pack(body)
            timings = {"decode": decoded - start, **stages, "encode": time.perf_counter() - encode_start}
            return wire.pack({**body, "timings_ms": {k: round(1e3 * v, 3) for k, v in timings.items()}})
        except (wire.WireError, ValueError) as e:
            if bare:
                return str(e)
            field = getattr(e, "field", "") or _field_of(str(e))
            return wire.pack({"type": "error", "id": request_id, "field": field, "message": str(e)})

    async def _infer(self, history: CameraHistory, observation: dict, deadline: float, superseded
                     ) -> tuple[np.ndarray, int, dict[str, float], CameraHistory]:
        """(trajectory (N, 3), requests in its batch, seconds of its stages inputs / queue /
        compute, ``history`` with the observation's frames) of one robot's observation, computed
        unless ``deadline`` (``perf_counter``) passes or the request is ``superseded()`` before
        its batch is computed; ``history`` is not touched."""
        loop = asyncio.get_running_loop()
        started = time.perf_counter()
        inputs, after = await loop.run_in_executor(self._inputs, self._build_inputs, history, observation)
        built = time.perf_counter()
        future = loop.create_future()
        await self._queue.put(_Request(inputs, future, built, deadline, superseded))
        trajectory, batch, queue_s, compute_s = await future
        return trajectory, batch, {"inputs": built - started, "queue": queue_s, "compute": compute_s}, after

    def _build_inputs(self, history: CameraHistory, observation: dict) -> tuple[dict, CameraHistory]:
        """One robot's inputs (one robot per connection: a batch of 1) and its history with the
        request's frames, ``history`` untouched (``transforms.next_inputs``)."""
        return transforms.next_inputs(self.policy.spec, self.policy.tokenizer, history, observation, batch_size=1)

    # ------------------------------------------------------------------ batching

    async def _batcher(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            batch = [await self._queue.get()]
            deadline = loop.time() + self.batch_wait_s
            while len(batch) < self.max_batch:
                remaining = deadline - loop.time()
                if remaining <= 0 and self._queue.empty():
                    break
                try:
                    batch.append(await asyncio.wait_for(self._queue.get(), max(remaining, 0.0)))
                except asyncio.TimeoutError:
                    break
            started = time.perf_counter()
            for r in batch:                      # shed what nobody waits for any more
                if r.deadline < started:
                    r.future.set_exception(
                        ValueError("timeout_ms: the request's deadline passed in the queue; dropped"))
                elif r.superseded():
                    r.future.set_exception(ValueError("id: the robot sent a newer request (it gave up on this "
                                                      "one); dropped"))
            batch = [r for r in batch if not r.future.done()]
            if not batch:
                continue
            size = next(b for b in self.buckets() if b >= len(batch))
            rows = [r.inputs for r in batch] + [batch[0].inputs] * (size - len(batch))
            stacked = {k: np.concatenate([one[k] for one in rows]) for k in batch[0].inputs}
            try:
                trajectories = await loop.run_in_executor(self._compute, self.policy.run, stacked)
            except Exception as e:  # noqa: BLE001 -- the requests get the error; the server goes on
                for r in batch:
                    if not r.future.done():
                        r.future.set_exception(ValueError(f"compute: {type(e).__name__}: {e}"))
                continue
            compute_s = time.perf_counter() - started
            self.batch_sizes.append(len(batch))
            for i, r in enumerate(batch):
                if not r.future.done():
                    r.future.set_result((trajectories[i], len(batch), started - r.queued, compute_s))

    # ------------------------------------------------------------------ running

    async def serve_forever(self, stop: asyncio.Event | None = None) -> None:
        """Listens until ``stop`` is set (or forever)."""
        self._queue = asyncio.Queue()
        await asyncio.get_running_loop().run_in_executor(self._compute, self.warm_up)
        batcher = asyncio.create_task(self._batcher())
        async with serve(self._handle, self.host, self.port, process_request=self._process_request,
                         max_size=self.max_message_bytes, compression=None) as server:
            self._server = server
            self.port = server.sockets[0].getsockname()[1]
            log.warning("serving %s on ws://%s:%d", self.name, self.host, self.port)
            self._started.set()
            try:
                await (stop.wait() if stop is not None else asyncio.Future())
            finally:
                batcher.cancel()

    def start_in_thread(self, timeout_s: float = 120.0) -> "ServerThread":
        """Runs the server in a background thread (for tests, benches and notebooks)."""
        thread = ServerThread(self)
        thread.start()
        if not self._started.wait(timeout_s):
            raise TimeoutError(f"server did not start within {timeout_s} s")
        return thread


class ServerThread(threading.Thread):
    """A ``PolicyServer`` on its own event loop; ``stop()`` ends it."""

    def __init__(self, server: PolicyServer):
        super().__init__(daemon=True, name="policy-server")
        self.server = server
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop_event: asyncio.Event | None = None

    def run(self) -> None:
        self._loop = asyncio.new_event_loop()
        self._stop_event = asyncio.Event()
        self._loop.run_until_complete(self.server.serve_forever(self._stop_event))

    @property
    def url(self) -> str:
        return f"ws://{self.server.host}:{self.server.port}"

    def stop(self, timeout_s: float = 10.0) -> None:
        if self._loop is not None and self._stop_event is not None:
            self._loop.call_soon_threadsafe(self._stop_event.set)
        self.join(timeout_s)


def authorized(header: str, token: str) -> bool:
    """Whether an ``Authorization`` header value carries ``token``: ``Bearer <token>`` or
    openpi's ``Api-Key <token>`` (the scheme in any case), compared in constant time."""
    scheme, _, given = header.partition(" ")
    match = hmac.compare_digest(given.encode("utf-8", "surrogateescape"), token.encode("utf-8", "surrogateescape"))
    return match and scheme.lower() in AUTH_SCHEMES


def check_envelope(request: dict) -> None:
    """A ``WireError`` naming the field unless ``request`` is an infer or reset request of this
    server's protocol version."""
    if request.get("type") not in ("infer", "reset"):
        raise wire.WireError(f"type: expected 'infer' or 'reset', got {request.get('type')!r}", "type")
    given = request.get("protocol")
    if given != PROTOCOL:
        raise wire.WireError(f"protocol: this server speaks protocol {PROTOCOL}, the request "
                             f"{'gives none' if given is None else f'gives {given!r}'} (update the client)",
                             "protocol")


def _deadline(start: float, budget) -> float:
    """``perf_counter`` time after which nobody waits for a request received at ``start`` with
    ``timeout_ms`` ``budget`` (inf without one; a number > 0 expected)."""
    if budget is None:
        return float("inf")
    if isinstance(budget, bool) or not isinstance(budget, (int, float, np.number)) or not budget > 0:
        raise wire.WireError(f"timeout_ms: expected a number of milliseconds > 0, got {budget!r}", "timeout_ms")
    return start + float(budget) / 1e3


def _field_of(message: str) -> str:
    """The field an error message starts with (``observation.images: ...``), else ''."""
    head = message.split(":", 1)[0]
    return head if head and " " not in head else ""


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m urbanvla_jax.serve", description=__doc__, allow_abbrev=False,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", required=True, help="bundle:DIR | checkpoint:RUN")
    parser.add_argument("--host", default="127.0.0.1", help="interface to bind (default: localhost only)")
    parser.add_argument("--port", type=cli.port, default=8000, help="TCP port, 0 for any free one")
    parser.add_argument("--token-file", default=None, metavar="PATH",
                        help=f"file holding the token clients must send (default: ${TOKEN_ENV}, or none); "
                             "not the token itself: a command line is visible to every user in ps")
    parser.add_argument("--max-batch", type=cli.positive_int, default=8)
    parser.add_argument("--batch-wait-ms", type=cli.non_negative_float, default=5.0)
    parser.add_argument("--max-message-mb", type=cli.positive_float, default=16.0)
    parser.add_argument("--no-example-check", action="store_true",
                        help="load a bundle without running its example (see policy.bundle.load_bundle)")
    args = parser.parse_args(argv)
    if not args.policy.startswith(registry.LEARNED):
        parser.error(f"--policy: expected bundle:DIR or checkpoint:RUN (a learned policy), got {args.policy!r}")
    try:
        token = read_token(args.token_file)
    except ValueError as e:
        parser.error(f"--token-file: {e}")
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    policy = registry.make_policy(args.policy, check_example=not args.no_example_check)
    if policy.spec.scene_features:
        parser.error(f"--policy: {args.policy} is an oracle-perception policy (it reads the simulator's privileged "
                     "scene, which no robot sends); evaluate it in the simulator instead")
    server = PolicyServer(policy, name=args.policy, host=args.host, port=args.port, token=token,
                          max_batch=args.max_batch, batch_wait_s=args.batch_wait_ms / 1e3,
                          max_message_bytes=int(args.max_message_mb * 2**20))
    asyncio.run(server.serve_forever())


if __name__ == "__main__":
    main()
