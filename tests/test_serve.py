"""The policy server and its client, on loopback only, every wait bounded."""
import concurrent.futures
import json
import time
import types
import urllib.error
import urllib.request

import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from urbanvla_jax.policy import checkpoint as policy_checkpoint
from urbanvla_jax.policy.runtime import RuntimePolicy
from urbanvla_jax.pytree import content_sha256
from urbanvla_jax.serving import client as client_lib
from urbanvla_jax.serving import server as server_lib
from urbanvla_jax.serving import wire
from urbanvla_jax.serving.wire import PROTOCOL


@pytest.fixture(scope="module")
def checkpoint_policy(sft_run):
    return policy_checkpoint.load_policy(sft_run[0])


@pytest.fixture
def server(checkpoint_policy):
    def start(**options):
        options = {"port": 0, "max_batch": 1, **options}
        thread = server_lib.PolicyServer(checkpoint_policy, name="checkpoint:tiny", **options).start_in_thread()
        started.append(thread)
        return thread

    started = []
    yield start
    for thread in started:
        thread.stop()


def _one(observation, b):
    return {k: getattr(observation, k)[b] for k in ("images", "gnss_pose", "nav_route", "nav_route_len")}


def test_served_trajectories_equal_the_in_process_policy(server, sft_run, observation):
    thread = server()
    robot = client_lib.PolicyClient(thread.url, timeout_s=30.0)
    reference = policy_checkpoint.load_policy(sft_run[0])
    reference.reset(1)
    robot.reset()
    assert robot.metadata["cameras"] == 4 and robot.metadata["image_size"] == [64, 64]
    assert robot.metadata["decision_hz"] == 2.0 and robot.metadata["policy"] == "checkpoint:tiny"
    assert robot.metadata["protocol"] == 2
    assert robot.metadata["model"] == {"kind": "checkpoint", "run": str(sft_run[0]), "step": 2,    # conftest's step
                                       "sha256": content_sha256(reference.params)}
    assert robot.metadata["input_spec"] == json.loads(json.dumps(reference.spec.to_dict()))
    for seed in range(3):                              # the history carries over decisions
        obs = observation(1, seed=seed)
        np.testing.assert_allclose(robot.infer(_one(obs, 0)), reference(obs)[0], atol=1e-5)
    assert set(robot.last_timings) == {"decode", "inputs", "queue", "compute", "encode"}
    robot.reset()                                      # a new episode: the history is cleared
    reference.reset(1)
    obs = observation(1, seed=7)
    np.testing.assert_allclose(robot.infer(_one(obs, 0)), reference(obs)[0], atol=1e-5)
    robot.close()


def test_concurrent_robots_are_batched_into_one_call(server, observation):
    thread = server(batch_wait_s=0.05, max_batch=4)
    remote = client_lib.RemotePolicy(thread.url, timeout_s=30.0)
    remote.reset(4)
    obs = observation(4)
    for _ in range(3):
        assert remote(obs).shape == (4, 8, 3)
    assert max(thread.server.batch_sizes) > 1
    remote.close()


def test_a_token_is_required_when_set(server, observation):
    thread = server(token="s3cret")
    with pytest.raises(client_lib.UnauthorizedError, match=r"refused the token \(HTTP 401\)"):
        client_lib.PolicyClient(thread.url, timeout_s=5.0).reset()
    with pytest.raises(client_lib.UnauthorizedError, match=r"refused the token \(HTTP 401\)"):
        client_lib.PolicyClient(thread.url, token="wrong", timeout_s=5.0).reset()
    good = client_lib.PolicyClient(thread.url, token="s3cret", timeout_s=30.0)
    assert good.infer(_one(observation(1), 0)).shape == (8, 3)
    good.close()


def test_bad_clients_do_not_disturb_a_good_one(server, checkpoint_policy, observation):
    thread = server(max_message_bytes=256 * 1024)
    good = client_lib.PolicyClient(thread.url, timeout_s=30.0)
    good.reset()
    obs = observation(1)
    first = good.infer(_one(obs, 0))

    with connect(thread.url, open_timeout=5, compression=None) as raw:
        wire.unpack(raw.recv(timeout=5))                                       # metadata
        raw.send(b"\xc1\xc1 not msgpack")
        assert wire.unpack(raw.recv(timeout=5))["type"] == "error"
        raw.send(wire.pack({"type": "infer", "id": 1, "protocol": PROTOCOL,
                            "observation": {**_one(obs, 0), "images": obs.images[:, :3]}}))
        reply = wire.unpack(raw.recv(timeout=30))
        assert reply["type"] == "error" and reply["field"] == "observation.images" and reply["id"] == 1
        raw.send(wire.pack({"type": "infer", "id": 2, "protocol": PROTOCOL, "observation": _one(obs, 0)})[:-100])
        assert wire.unpack(raw.recv(timeout=5))["type"] == "error"                # truncated
        raw.send(wire.pack({"type": "launch", "id": 3, "protocol": PROTOCOL}))
        assert wire.unpack(raw.recv(timeout=5))["field"] == "type"
        raw.send(wire.pack({"type": "infer", "id": 4, "protocol": PROTOCOL, "timeout_ms": 1e-3,
                            "observation": vars(obs)}))
        shed = wire.unpack(raw.recv(timeout=30))                              # nobody waits: not computed
        assert shed["type"] == "error" and shed["field"] == "timeout_ms" and shed["id"] == 4, shed
        assert good.infer(_one(observation(1, seed=1), 0)).shape == (8, 3)     # in between: served
    with connect(thread.url, open_timeout=5, compression=None, max_size=None) as big:
        wire.unpack(big.recv(timeout=5))
        big.send(b"\x00" * (512 * 1024))                                      # over the limit
        with pytest.raises(ConnectionClosed) as closed:
            big.recv(timeout=5)
        assert closed.value.rcvd.code == 1009
    again = client_lib.PolicyClient(thread.url, timeout_s=30.0)
    again.reset()
    np.testing.assert_allclose(again.infer(_one(obs, 0)), first, atol=1e-6)    # the server is intact
    good.close()
    again.close()


def test_a_dead_server_is_an_error_within_the_timeout_and_the_client_reconnects(server, observation):
    thread = server()
    port = thread.server.port
    robot = client_lib.PolicyClient(thread.url, timeout_s=0.5, backoff_s=(0.05, 0.2))
    robot.reset()
    obs = _one(observation(1), 0)
    robot.timeout_s = 30.0
    robot.infer(obs)                                   # compiled
    robot.timeout_s = 0.5
    thread.stop()
    start = time.monotonic()
    with pytest.raises(ConnectionError):
        robot.infer(obs)
    assert time.monotonic() - start < 0.6
    server(port=port)                                  # back on the same port
    deadline = time.monotonic() + 10.0
    while True:
        try:
            assert robot.infer(obs).shape == (8, 3)
            break
        except ConnectionError:
            assert time.monotonic() < deadline, "the client did not reconnect"
            time.sleep(0.05)
    robot.close()


def _session(url, requests):
    """The replies, in order, to ``requests`` (observation dicts, or whole request maps) sent on one
    raw connection."""
    replies = []
    with connect(url, open_timeout=5, compression=None) as raw:
        assert wire.unpack(raw.recv(timeout=5))["type"] == "metadata"
        for i, request in enumerate(requests):
            message = request if "type" in request else {"type": "infer", "id": i, "observation": request}
            raw.send(wire.pack({"id": i, "protocol": PROTOCOL, **message}))
            replies.append(wire.unpack(raw.recv(timeout=30)))
    return replies


def test_a_rejected_request_leaves_the_camera_history_as_it_was(server, observation):
    thread = server()
    x, y, z = (vars(observation(1, seed=s)) for s in (11, 12, 13))        # batches of one robot
    degenerate = {**y, "nav_route": np.zeros_like(y["nav_route"])}       # no two distinct points: no roadbook
    strings = {**y, "gnss_pose": [["0.0", "0.0", "0.0"]]}
    shed = {"type": "infer", "timeout_ms": 1e-3, "observation": y}       # dropped in the queue
    replies = _session(thread.url, [x, degenerate, strings, shed, z])
    assert [r["type"] for r in replies] == ["trajectory", "error", "error", "error", "trajectory"], replies
    assert "at least 2 distinct points" in replies[1]["message"]
    assert replies[2]["field"] == "observation.gnss_pose" and replies[2]["id"] == 2
    assert "expected numbers" in replies[2]["message"]
    assert replies[3]["field"] == "timeout_ms"
    x_then_z = _session(thread.url, [x, z])
    y_then_z = _session(thread.url, [y, z])
    np.testing.assert_array_equal(replies[0]["trajectory"], x_then_z[0]["trajectory"])
    np.testing.assert_allclose(replies[4]["trajectory"], x_then_z[1]["trajectory"], atol=1e-6, rtol=0)
    # The frame before Z matters (T = 2 frames): had Y's images been kept, Z's trajectory would differ.
    assert np.max(np.abs(y_then_z[1]["trajectory"] - x_then_z[1]["trajectory"])) > 1e-3


def test_an_envelope_of_another_protocol_version_is_refused_by_name(server, observation):
    thread = server()
    obs = vars(observation(1))
    replies = _session(thread.url, [{"type": "infer", "protocol": 1, "observation": obs},
                                    {"type": "reset", "protocol": None}, obs])
    assert [r["type"] for r in replies] == ["error", "error", "trajectory"], replies
    assert replies[0]["field"] == "protocol" and replies[0]["id"] == 0
    assert "this server speaks protocol 2, the request gives 1" in replies[0]["message"]
    assert "this server speaks protocol 2, the request gives none" in replies[1]["message"]


def test_healthz_answers_without_a_token_and_nothing_else_does(server):
    thread = server(token="s3cret")
    base = f"http://127.0.0.1:{thread.server.port}"
    with urllib.request.urlopen(f"{base}/healthz", timeout=5) as response:
        assert response.status == 200 and response.read() == b"OK\n"
    with pytest.raises(urllib.error.HTTPError) as refused:
        urllib.request.urlopen(f"{base}/", timeout=5)
    assert refused.value.code == 401
    with pytest.raises(client_lib.UnauthorizedError, match="refused the token"):
        client_lib.PolicyClient(thread.url, timeout_s=5.0).connect()


@pytest.fixture
def bounded():
    """``bounded(seconds, fn, *args)``: fn(*args), failing when it takes longer (openpi's client
    waits without a timeout; stopping the server, after this fixture, frees its thread)."""
    pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="openpi")
    yield lambda seconds, fn, *args: pool.submit(fn, *args).result(timeout=seconds)
    pool.shutdown(wait=False)


OPENPI = "pip install --no-deps openpi-client==0.1.2 typing_extensions (see .ci/run)"


# websockets >= 17.1 warns that openpi's client opens its connection outside a context manager.
@pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")
def test_openpis_own_client_drives_the_server_unmodified(server, checkpoint_policy, observation, bounded):
    pytest.importorskip("openpi_client", reason=f"openpi-client: {OPENPI}")
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    thread = server(token="s3cret")
    openpi = bounded(60, WebsocketClientPolicy, "127.0.0.1", thread.server.port, "s3cret")   # Api-Key <key>
    metadata = openpi.get_server_metadata()
    assert metadata["type"] == "metadata" and metadata["protocol"] == 2 and metadata["image_size"] == [64, 64]
    assert metadata["model"]["kind"] == "checkpoint"
    reference = RuntimePolicy(checkpoint_policy.spec, checkpoint_policy.tokenizer, checkpoint_policy.act)
    reference.reset(1)
    for seed, batch_axis in ((0, False), (1, True)):             # one robot's fields with or without it
        obs = observation(1, seed=seed)
        reply = bounded(60, openpi.infer, vars(obs) if batch_axis else _one(obs, 0))
        expected = reference(obs)[0]
        np.testing.assert_allclose(reply["actions"], expected, atol=1e-5)
        np.testing.assert_array_equal(reply["trajectory"], reply["actions"])
        assert reply["actions"].shape == (8, 3) and reply["actions"].dtype == np.float32
        assert reply["server_timing"]["infer_ms"] > 0 and set(reply["timings_ms"]) >= {"inputs", "compute"}
    bad = observation(1, seed=2)
    with pytest.raises(RuntimeError, match="observation.images: expected"):
        bounded(60, openpi.infer, {**_one(bad, 0), "images": bad.images[0, :3]})
    obs = observation(1, seed=3)                                 # the same connection goes on, history intact
    np.testing.assert_allclose(bounded(60, openpi.infer, _one(obs, 0))["actions"], reference(obs)[0], atol=1e-5)
    with pytest.raises(InvalidStatus) as refused:
        bounded(60, WebsocketClientPolicy, "127.0.0.1", thread.server.port, "wrong")
    assert refused.value.response.status_code == 401


def _l_route_observation(observation, batch):
    """``observation(batch)`` on a route that turns left 10 m ahead, with the navigation app saying
    "turn right" there (turns (B, 1, 3)): the roadbook follows the app, not corner detection."""
    obs = vars(observation(batch))
    route = np.zeros((batch, 16, 2))
    route[:, :6, 0] = np.linspace(0.0, 10.0, 6)
    route[:, 6:, 0], route[:, 6:, 1] = 10.0, np.linspace(2.0, 20.0, 10)
    return {**obs, "nav_route": route, "turns": np.tile([[[10.0, 0.0, -1.0]]], (batch, 1, 1))}


def test_remote_policy_sends_the_apps_turns(checkpoint_policy, observation):
    seen = []

    def recording_act(inputs):
        seen.append(inputs)
        return checkpoint_policy.act(inputs)

    served = RuntimePolicy(checkpoint_policy.spec, checkpoint_policy.tokenizer, recording_act)
    thread = server_lib.PolicyServer(served, port=0, max_batch=1).start_in_thread()
    reference = RuntimePolicy(checkpoint_policy.spec, checkpoint_policy.tokenizer, checkpoint_policy.act)
    fields = _l_route_observation(observation, 1)
    text = checkpoint_policy.tokenizer.decode
    corners = reference.inputs({k: v for k, v in fields.items() if k != "turns"})
    assert "Turn left in 10 meters" in text(corners["tokens"][0][corners["token_mask"][0]].tolist())
    remote = client_lib.RemotePolicy(thread.url, timeout_s=30.0)
    try:
        for form in (types.SimpleNamespace(**fields), fields, types.MappingProxyType(fields)):
            remote.reset(1)
            reference.reset(1)
            trajectory = remote(form)
            expected_inputs = reference.inputs(fields)
            tokens = seen[-1]["tokens"][0][seen[-1]["token_mask"][0]]
            assert "Turn right in 10 meters" in text(tokens.tolist()), type(form)
            for key in ("tokens", "token_mask", "roadbook"):
                np.testing.assert_array_equal(seen[-1][key], expected_inputs[key])
            reference.reset(1)
            np.testing.assert_allclose(trajectory, reference(fields), atol=1e-5)
    finally:
        remote.close()
        thread.stop()
