"""PolicyClient against small loopback servers written here: one deadline per call, the protocol
version checked, the fields it sends; tokens read from files."""
import contextlib
import threading
import time
import types

import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.server import serve

from urbanvla_jax.serving import client as client_lib
from urbanvla_jax.serving import server as server_lib
from urbanvla_jax.serving import wire

SLACK_S = 0.25           # scheduling on a loaded 2-core machine
RAMP = np.arange(24, dtype=np.float32).reshape(8, 3)


@contextlib.contextmanager
def fake_server(metadata_delay_s: float = 0.0, reply_delay_s: float = 0.0, protocol: int = wire.PROTOCOL,
                trajectory=RAMP, trajectory_kind: str | None = "timed"):
    """(url, the requests it received): a server that waits ``metadata_delay_s`` before its metadata
    and ``reply_delay_s`` before each reply, answering every infer with ``trajectory`` (an (8, 3)
    ramp); its input spec says ``trajectory_kind`` (None: a spec without the field)."""
    spec = {} if trajectory_kind is None else {"trajectory_kind": trajectory_kind}
    requests = []

    def handler(connection):
        time.sleep(metadata_delay_s)
        try:
            connection.send(wire.pack({"type": "metadata", "protocol": protocol, "image_size": [48, 64],
                                       "input_spec": spec}))
            for message in connection:
                request = wire.unpack(message)
                requests.append(request)
                time.sleep(reply_delay_s)
                reply = ({"type": "reset", "id": request["id"]} if request["type"] == "reset" else
                         {"type": "trajectory", "id": request["id"], "batch": 1,
                          "trajectory": trajectory})
                connection.send(wire.pack(reply))
        except ConnectionClosed:
            pass

    with serve(handler, "127.0.0.1", 0, compression=None) as server:
        threading.Thread(target=server.serve_forever, daemon=True).start()
        yield f"ws://127.0.0.1:{server.socket.getsockname()[1]}", requests


def _observation(**optional):
    """One robot's observation without the batch axis (4 cameras of 8x8), ``optional`` fields added."""
    route = np.stack([np.linspace(0.0, 30.0, 16), np.zeros(16)], -1)
    return {"images": np.zeros((4, 8, 8, 3), np.uint8), "gnss_pose": np.zeros(3), "nav_route": route,
            "nav_route_len": np.int64(16), **optional}


@pytest.mark.parametrize("call", ["infer", "reset", "connect"])
def test_one_deadline_covers_connecting_the_metadata_and_the_reply(call):
    # Metadata after 0.4 s, the reply 0.4 s later: each within 0.5 s, together not.
    with fake_server(metadata_delay_s=0.4, reply_delay_s=0.4) as (url, _):
        robot = client_lib.PolicyClient(url, timeout_s=0.5)
        start = time.monotonic()
        if call == "connect":
            assert robot.connect()["image_size"] == [48, 64]        # the metadata alone fits
        else:
            with pytest.raises((TimeoutError, ConnectionError)):
                robot.infer(_observation()) if call == "infer" else robot.reset()
        assert time.monotonic() - start < 0.5 + SLACK_S
        robot.close()


def test_metadata_later_than_the_timeout_is_a_connection_error_within_it():
    with fake_server(metadata_delay_s=1.0) as (url, _):
        robot = client_lib.PolicyClient(url, timeout_s=0.3)
        start = time.monotonic()
        with pytest.raises(ConnectionError, match="cannot connect"):
            robot.connect()
        assert time.monotonic() - start < 0.3 + SLACK_S
        robot.close()


def test_a_call_that_fits_returns_and_connect_gives_the_metadata():
    with fake_server(metadata_delay_s=0.1, reply_delay_s=0.1) as (url, requests):
        robot = client_lib.PolicyClient(url, timeout_s=2.0)
        metadata = robot.connect()
        assert metadata == {"type": "metadata", "protocol": wire.PROTOCOL, "image_size": [48, 64],
                            "input_spec": {"trajectory_kind": "timed"}}
        assert robot.connect() is metadata                          # connected: no second handshake
        np.testing.assert_array_equal(robot.infer(_observation()), np.arange(24).reshape(8, 3))
        assert requests[0]["protocol"] == wire.PROTOCOL and 0 < requests[0]["timeout_ms"] <= 2000.0
        robot.close()


def test_connect_to_nothing_is_a_connection_error_within_the_timeout():
    with fake_server() as (url, _):
        pass                                                        # closed: nobody listens there
    robot = client_lib.PolicyClient(url, timeout_s=0.5)
    start = time.monotonic()
    with pytest.raises(ConnectionError):
        robot.connect()
    assert time.monotonic() - start < 0.5 + SLACK_S


def test_a_server_of_another_protocol_version_is_a_protocol_error():
    with fake_server(protocol=1) as (url, requests):
        robot = client_lib.PolicyClient(url, timeout_s=2.0)
        with pytest.raises(client_lib.ProtocolError, match="server speaks protocol 1, this client protocol 2"):
            robot.connect()
        assert issubclass(client_lib.ProtocolError, ConnectionError) and requests == []
        robot.close()


@pytest.mark.parametrize("kind", [None, "arc"])
def test_a_server_whose_trajectories_are_not_timed_is_refused_before_any_request(kind):
    with fake_server(trajectory_kind=kind) as (url, requests):
        robot = client_lib.PolicyClient(url, timeout_s=2.0)
        with pytest.raises(client_lib.RefusedError, match=f"trajectories of kind {kind!r}.*trajectory_kind"):
            robot.connect()
        assert requests == []
        robot.close()


def test_every_request_carries_the_protocol_and_the_optional_fields_present():
    turns = np.array([[10.0, 0.0, -1.0], [np.nan, np.nan, np.nan]])
    with fake_server() as (url, requests):
        robot = client_lib.PolicyClient(url, timeout_s=5.0)
        robot.reset()
        robot.infer(_observation(turns=turns, image_time=np.float64(12.5)))
        robot.infer(_observation(turns=None))
        remote = client_lib.RemotePolicy(url, timeout_s=5.0)
        remote.reset(2)
        batch = {k: np.stack([v, v]) for k, v in _observation(turns=turns, image_time=np.float64(3.0)).items()}
        remote(types.SimpleNamespace(**batch))                      # the simulator's way: attributes
        remote.close()
        robot.close()
    assert [r["type"] for r in requests[:3]] == ["reset", "infer", "infer"]
    assert all(r["protocol"] == wire.PROTOCOL for r in requests)
    sent = requests[1]["observation"]
    assert set(sent) == {"images", "gnss_pose", "nav_route", "nav_route_len", "turns", "image_time"}
    np.testing.assert_array_equal(sent["turns"], turns[None])
    np.testing.assert_array_equal(sent["image_time"], [12.5])
    assert sent["images"].shape == (1, 4, 8, 8, 3) and sent["nav_route_len"].shape == (1,)
    assert set(requests[2]["observation"]) == {"images", "gnss_pose", "nav_route", "nav_route_len"}
    remote_sent = [r["observation"] for r in requests[3:] if r["type"] == "infer"]
    assert len(remote_sent) == 2
    for sent in remote_sent:
        np.testing.assert_array_equal(sent["turns"], turns[None])
        np.testing.assert_array_equal(sent["image_time"], [3.0])


def test_read_token_reads_the_file_else_the_environment(tmp_path, monkeypatch):
    monkeypatch.delenv(client_lib.TOKEN_ENV, raising=False)
    assert client_lib.read_token(None) is None
    monkeypatch.setenv(client_lib.TOKEN_ENV, "from-env")
    assert client_lib.read_token(None) == "from-env"
    good = tmp_path / "token"
    good.write_text("  s3cret\n")
    assert client_lib.read_token(str(good)) == "s3cret"
    empty, two = tmp_path / "empty", tmp_path / "two"
    empty.write_text("\n")
    two.write_text("one\ntwo\n")
    for path, problem in ((empty, "empty"), (two, "expected one token"), (tmp_path / "missing", "cannot be read"),
                          (tmp_path, "cannot be read")):
        with pytest.raises(ValueError, match=rf"token file {path}: {problem}"):
            client_lib.read_token(str(path))


def test_serve_takes_a_token_file_not_a_token(tmp_path, capsys):
    with pytest.raises(SystemExit):
        server_lib.main(["--policy", "checkpoint:/nowhere", "--token", "s3cret"])
    assert "unrecognized arguments: --token s3cret" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        server_lib.main(["--policy", "checkpoint:/nowhere", "--token-file", str(tmp_path / "missing")])
    assert f"--token-file: token file {tmp_path / 'missing'}: cannot be read" in capsys.readouterr().err


def test_authorization_takes_bearer_and_openpis_api_key():
    assert server_lib.authorized("Bearer s3cret", "s3cret") and server_lib.authorized("Api-Key s3cret", "s3cret")
    assert server_lib.authorized("bearer s3cret", "s3cret")
    for header in ("", "s3cret", "Basic s3cret", "Bearer s3cre", "Bearer s3cret ", "Bearer  s3cret", "Api-Key \udcff"):
        assert not server_lib.authorized(header, "s3cret"), header


@pytest.mark.parametrize("trajectory", ["forward", [[1.0, 0.0], [2.0]], None, np.array([True, False])])
def test_a_reply_whose_trajectory_is_not_numbers_is_a_server_error(trajectory):
    with fake_server(trajectory=trajectory) as (url, _):
        robot = client_lib.PolicyClient(url, timeout_s=2.0)
        with pytest.raises(client_lib.ServerError, match="trajectory: expected an array of numbers"):
            robot.infer(_observation())
        robot.close()


def test_a_deadline_given_to_a_call_bounds_it_below_the_timeout():
    with fake_server(reply_delay_s=0.6) as (url, _):
        robot = client_lib.PolicyClient(url, timeout_s=5.0)
        robot.connect()
        start = time.monotonic()
        with pytest.raises(TimeoutError, match="no reply in time"):
            robot.infer(_observation(), time.monotonic() + 0.2)
        assert time.monotonic() - start < 0.2 + SLACK_S
        robot.close()
