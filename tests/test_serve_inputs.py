"""Malformed observations sent to a real policy server: each is an error reply naming its field,
made before any compute, and the server answers the next good request."""
import msgpack
import numpy as np
import pytest
from websockets.sync.client import connect

from urbanvla_jax.policy import checkpoint as policy_checkpoint
from urbanvla_jax.policy.runtime import RuntimePolicy
from urbanvla_jax.serving import client as client_lib
from urbanvla_jax.serving import server as server_lib
from urbanvla_jax.serving import wire
from urbanvla_jax.serving.wire import PROTOCOL

# A straight 30 m route of 16 points along +x, metres.
STRAIGHT = np.stack([np.linspace(0.0, 30.0, 16), np.zeros(16)], -1)
# One robot's fields out of their physical range, the field its error names and a part of its message.
MALFORMED = {
    "far pose": ({"gnss_pose": np.array([1e300, 0.0, 0.0])}, "observation.gnss_pose",
                 "x, y must be finite world metres, |x| and |y| at most 1,000,000 m from the frame's origin, "
                 "got [1e+300, 0.0]"),
    "NaN yaw": ({"gnss_pose": np.array([0.0, 0.0, np.nan])}, "observation.gnss_pose",
                "yaw must be finite radians, got nan"),
    "infinite route point": ({"nav_route": np.where(np.arange(16)[:, None] == 5, np.inf, STRAIGHT)},
                             "observation.nav_route", "points must be finite world metres"),
    "length past the points": ({"nav_route_len": np.int32(40)}, "observation.nav_route_len",
                               "expected a whole number of route points from 2 to 16 (the points nav_route holds), "
                               "got 40"),
    "negative length": ({"nav_route_len": np.int32(-1)}, "observation.nav_route_len", "from 2 to 16 (the points"),
    "one point": ({"nav_route_len": np.int32(1)}, "observation.nav_route_len", "from 2 to 16 (the points"),
    "identical points": ({"nav_route": np.full((16, 2), 3.0)}, "observation.nav_route",
                         "expected at least 2 distinct points among its first 16 (nav_route_len), got 16 that "
                         "coincide at [3.0, 3.0]"),
    "turn of no direction": ({"turns": np.array([[12.0, 0.0, np.nan]])}, "observation.turns",
                             "direction must be finite (+1 left, -1 right, 0 none), got nan"),
    "infinite capture time": ({"image_time": np.float64(np.inf)}, "observation.image_time",
                              "capture times must be finite seconds, got inf"),
}


@pytest.fixture(scope="module")
def served(sft_run):
    """(the server's thread, the model inputs of each compute it ran after its warm-up)."""
    policy = policy_checkpoint.load_policy(sft_run[0])
    computed = []

    def act(inputs):
        computed.append(inputs)
        return policy.act(inputs)

    thread = server_lib.PolicyServer(RuntimePolicy(policy.spec, policy.tokenizer, act), port=0,
                                     max_batch=1).start_in_thread()
    computed.clear()
    yield thread, computed
    thread.stop()


def _good(seed=0):
    """One robot's observation at the start of the ``STRAIGHT`` route, heading +x."""
    images = np.random.default_rng(seed).integers(0, 256, (4, 64, 64, 3), dtype=np.uint8)
    return {"images": images, "gnss_pose": np.zeros(3), "nav_route": STRAIGHT, "nav_route_len": np.int32(16),
            "image_time": np.float64(seed)}


def test_each_observation_out_of_range_is_an_error_naming_its_field(served):
    thread, computed = served
    robot = client_lib.PolicyClient(thread.url, timeout_s=30.0)
    try:
        for seed, (name, (fields, field, message)) in enumerate(MALFORMED.items()):
            before = len(computed)
            with pytest.raises(client_lib.ServerError) as refused:
                robot.infer({**_good(seed), **fields})
            assert refused.value.field == field, name
            assert str(refused.value).startswith(f"{field}: ") and message in str(refused.value), name
            assert len(computed) == before, f"{name}: computed"
            assert np.all(np.isfinite(robot.infer(_good(seed)))), name          # the next one is served
        assert robot.connections == 1
    finally:
        robot.close()


def test_positions_at_the_edge_of_the_world_frame_are_served_finite(served):
    thread, _ = served
    edge = np.array([1e6, -1e6])
    robot = client_lib.PolicyClient(thread.url, timeout_s=30.0)
    try:
        far = {**_good(), "gnss_pose": np.array([*edge, 0.3]), "nav_route": edge - STRAIGHT}
        assert np.all(np.isfinite(robot.infer(far)))
    finally:
        robot.close()


def _request(observation: bytes) -> bytes:
    """msgpack bytes of an infer request whose observation is the msgpack map ``observation``."""
    head = wire.pack({"type": "infer", "id": 7, "protocol": PROTOCOL})
    return bytes([head[0] + 1]) + head[1:] + msgpack.packb("observation") + observation


def test_a_deeply_nested_field_is_an_error_naming_it_and_the_depth_allowed(served):
    thread, computed = served
    good = {k: np.asarray(v)[None] for k, v in _good().items()}
    rest = wire.pack({k: v for k, v in good.items() if k != "gnss_pose"})
    with connect(thread.url, open_timeout=5, compression=None) as raw:
        wire.unpack(raw.recv(timeout=5))                                       # metadata
        for depth in (900, 5000):                                              # msgpack's packer stops at 512
            pose = msgpack.packb("gnss_pose") + b"\x91" * depth + msgpack.packb(0.0)
            before = len(computed)
            raw.send(_request(bytes([rest[0] + 1]) + rest[1:] + pose))
            reply = wire.unpack(raw.recv(timeout=30))
            assert reply["type"] == "error" and reply["field"] == "observation.gnss_pose", reply
            assert reply["message"].startswith("observation.gnss_pose: maps and lists nested more than 16 deep "
                                               "(a message may nest at most 16"), reply
            assert len(computed) == before
            raw.send(wire.pack({"type": "infer", "id": 8, "protocol": PROTOCOL, "observation": good}))
            reply = wire.unpack(raw.recv(timeout=30))
            assert reply["type"] == "trajectory" and np.all(np.isfinite(reply["trajectory"])), reply
