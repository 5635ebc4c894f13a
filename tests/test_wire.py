"""The server's wire format: openpi's msgpack-numpy layout, nothing executed, malformed input named."""
import functools

import msgpack
import numpy as np
import pytest

from urbanvla_jax.serving import wire

OPENPI = "pip install --no-deps openpi-client==0.1.2 typing_extensions (see .ci/run)"


def test_arrays_and_scalars_round_trip_with_their_dtype_and_shape():
    message = {"type": "infer", "id": 3, "observation": {
        "images": np.arange(2 * 3 * 4 * 3, dtype=np.uint8).reshape(1, 2, 3, 4, 3),
        "gnss_pose": np.array([[1.5, -2.25, 0.1]]), "mask": np.array([True, False]),
        "big_endian": np.array([1.0, 2.0], ">f4"), "strided": np.arange(12.0).reshape(3, 4)[:, ::2],
        "count": np.int32(7), "flag": np.bool_(True)}}
    back = wire.unpack(wire.pack(message))
    assert back["type"] == "infer" and back["id"] == 3
    observation = back["observation"]
    for key in ("images", "gnss_pose", "mask", "strided"):
        np.testing.assert_array_equal(observation[key], message["observation"][key])
        assert observation[key].dtype == message["observation"][key].dtype
    np.testing.assert_array_equal(observation["big_endian"], [1.0, 2.0])
    assert observation["big_endian"].dtype == np.float32
    assert type(observation["count"]) is np.int32 and observation["count"] == 7
    assert type(observation["flag"]) is np.bool_ and observation["flag"]


def test_pack_writes_openpis_layout_byte_for_byte():
    # openpi_client.msgpack_numpy: bytes keys, in this order; the dtype little-endian; numpy
    # scalars as __npgeneric__ maps. Written out by hand here.
    array = np.arange(6, dtype=np.float32).reshape(2, 3)
    expected = msgpack.packb({"a": {b"__ndarray__": True, b"data": array.tobytes(), b"dtype": "<f4", b"shape": [2, 3]},
                              "n": {b"__npgeneric__": True, b"data": 16, b"dtype": "<i8"}}, use_bin_type=True)
    assert wire.pack({"a": array, "n": np.int64(16)}) == expected
    big = np.array([1.0, -2.0], ">f8")
    little = msgpack.packb({b"__ndarray__": True, b"data": np.array([1.0, -2.0], "<f8").tobytes(), b"dtype": "<f8",
                            b"shape": [2]}, use_bin_type=True)
    assert wire.pack(big) == little


def test_the_str_keyed_layout_of_protocol_1_still_decodes():
    old = msgpack.packb({"x": {"__ndarray__": True, "dtype": "<i2", "shape": [2], "data": b"\x01\x00\xff\xff"}})
    np.testing.assert_array_equal(wire.unpack(old)["x"], np.array([1, -1], np.int16))


@pytest.mark.parametrize("bytes_keys", [True, False], ids=["openpi_layout", "str_layout"])
def test_malformed_arrays_name_the_field(bytes_keys):
    def array(**fields):
        key = (lambda k: k.encode()) if bytes_keys else (lambda k: k)
        return {key("__ndarray__"): True, **{key(k): v for k, v in fields.items()}}

    cases = [
        (array(dtype="<f4", shape=[2, 2], data=b"\x00" * 12), r"12 bytes do not fill shape \(2, 2\) of float32"),
        (array(dtype="|O", shape=[1], data=b"\x00" * 8), "malformed array"),
        (array(dtype="<c8", shape=[1], data=b"\x00" * 8), "numeric and bool only"),
        (array(dtype="not a dtype", shape=[1], data=b"\x00"), "malformed array"),
        (array(dtype="<f4", shape=[2.0], data=b"\x00" * 8), "expected a list of sizes >= 0"),
        (array(dtype="<f4", shape=[-1], data=b""), "expected a list of sizes >= 0"),
        (array(dtype="<f4", shape=[1], data="text"), "data of type str, expected bytes"),
        (array(dtype="<f4", data=b"\x00" * 4), "shape None"),
    ]
    for encoded, problem in cases:
        with pytest.raises(wire.WireError, match=rf"observation\.images: .*{problem}") as err:
            wire.unpack(msgpack.packb({"observation": {"images": encoded}}, use_bin_type=True))
        assert err.value.field == "observation.images"


def test_malformed_messages_and_scalars_are_errors():
    with pytest.raises(wire.WireError, match="not a msgpack message"):
        wire.unpack(b"\xc1\xc1garbage")
    with pytest.raises(wire.WireError, match="expected a binary msgpack frame, got str"):
        wire.unpack("text")
    with pytest.raises(wire.WireError):
        wire.unpack(wire.pack({"a": np.zeros((4, 4), np.float32)})[:-9])
    for data, dtype in ((300, "|u1"), (1.5, "<i4"), (True, "<f4"), ("1", "<f4"), (1, "|b1")):
        scalar = msgpack.packb({"n": {b"__npgeneric__": True, b"data": data, b"dtype": dtype}}, use_bin_type=True)
        with pytest.raises(wire.WireError, match="n: malformed scalar") as err:
            wire.unpack(scalar)
        assert err.value.field == "n"
    for value in (np.array(["a"], object), np.array([1j]), np.complex64(1j), np.datetime64("2026-01-01")):
        with pytest.raises(TypeError, match="do not travel"):
            wire.pack({"x": value})


def _nested_in_gnss_pose(depth):
    """msgpack bytes of ``{"observation": {"gnss_pose": [[...[0]...]]}}``, ``depth`` lists deep (by
    hand: msgpack's packer stops at 512)."""
    field = msgpack.packb("observation") + b"\x81" + msgpack.packb("gnss_pose")
    return b"\x81" + field + b"\x91" * depth + b"\x00"


def test_nesting_deeper_than_max_depth_is_refused_naming_the_field():
    allowed = wire.MAX_DEPTH - 2                                       # below the two maps
    assert wire.unpack(_nested_in_gnss_pose(allowed))["observation"]["gnss_pose"] == functools.reduce(
        lambda inner, _: [inner], range(allowed), 0)
    for depth in (allowed + 1, 900, 100_000):                          # 100,000: past msgpack's own stack
        with pytest.raises(wire.WireError, match=r"^observation\.gnss_pose: maps and lists nested more than 16 deep "
                                                 r"\(a message may nest at most 16") as err:
            wire.unpack(_nested_in_gnss_pose(depth))
        assert err.value.field == "observation.gnss_pose"
    with pytest.raises(wire.WireError, match="^message: maps and lists nested more than 16 deep") as err:
        wire.unpack(b"\x91" * 900 + b"\x00")
    assert err.value.field == ""
    images = wire.unpack(msgpack.packb({"observation": {"images": np.zeros((1, 2, 3, 4, 3), np.uint8).tolist()}}))
    assert np.asarray(images["observation"]["images"]).shape == (1, 2, 3, 4, 3)     # arrays as nested lists


def test_map_keys_must_be_strings_and_nothing_may_follow_the_message():
    with pytest.raises(wire.WireError, match="^observation: map keys must be strings, got a key of type int") as err:
        wire.unpack(msgpack.packb({"observation": {1: 2.0}}))
    assert err.value.field == "observation"
    with pytest.raises(wire.WireError, match="^message: map keys must be strings, got a key of type list"):
        wire.unpack(msgpack.packb({(1, 2): 0}))
    with pytest.raises(wire.WireError, match=r"not a msgpack message \(1 bytes after its end\)"):
        wire.unpack(msgpack.packb({"a": 1}) + b"\x00")
    message = {"a": [], "b": {}, "c": [None, {"d": [[], {}]}], "e": None, b"raw": "x"}
    assert wire.unpack(msgpack.packb(message, use_bin_type=True)) == message
    assert wire.unpack(msgpack.packb(None)) is None and wire.unpack(msgpack.packb([])) == []


def test_openpis_msgpack_numpy_reads_ours_and_we_read_its():
    msgpack_numpy = pytest.importorskip("openpi_client.msgpack_numpy", reason=f"openpi-client: {OPENPI}")
    message = {"images": np.arange(2 * 4 * 3, dtype=np.uint8).reshape(1, 2, 4, 3),
               "gnss_pose": np.array([[1.5, -2.25, 0.1]]), "mask": np.array([True, False]),
               "nav_route_len": np.int64(16), "scale": np.float32(0.5), "empty": np.zeros((0, 3), np.float32)}
    assert wire.pack(message) == msgpack_numpy.packb(message)
    for back in (wire.unpack(msgpack_numpy.packb(message)), msgpack_numpy.unpackb(wire.pack(message))):
        assert set(back) == set(message)
        for key, value in message.items():
            np.testing.assert_array_equal(back[key], value)
            assert back[key].dtype == value.dtype and np.shape(back[key]) == np.shape(value)
    big = np.array([1.0, 2.0], ">f4")
    np.testing.assert_array_equal(msgpack_numpy.unpackb(wire.pack({"x": big}))["x"], [1.0, 2.0])
    np.testing.assert_array_equal(wire.unpack(msgpack_numpy.packb({"x": big}))["x"], [1.0, 2.0])
