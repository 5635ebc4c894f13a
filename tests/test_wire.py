"""The server's wire format: msgpack with raw numpy arrays, nothing executed, malformed input named."""
import msgpack
import numpy as np
import pytest

from urbanvla_jax.serving import wire


def test_arrays_round_trip_with_their_dtype_and_shape():
    message = {"type": "infer", "id": 3, "observation": {
        "images": np.arange(2 * 3 * 4 * 3, dtype=np.uint8).reshape(1, 2, 3, 4, 3),
        "gnss_pose": np.array([[1.5, -2.25, 0.1]]), "mask": np.array([True, False]),
        "big_endian": np.array([1.0, 2.0], ">f4"), "count": np.int32(7)}}
    back = wire.unpack(wire.pack(message))
    assert back["type"] == "infer" and back["id"] == 3 and back["observation"]["count"] == 7
    for key in ("images", "gnss_pose", "mask"):
        np.testing.assert_array_equal(back["observation"][key], message["observation"][key])
        assert back["observation"][key].dtype == message["observation"][key].dtype
    np.testing.assert_array_equal(back["observation"]["big_endian"], [1.0, 2.0])


def test_malformed_messages_name_the_field():
    with pytest.raises(wire.WireError, match="not a msgpack message"):
        wire.unpack(b"\xc1\xc1garbage")
    truncated = wire.pack({"a": np.zeros((4, 4), np.float32)})[:-9]
    with pytest.raises(wire.WireError):
        wire.unpack(truncated)
    short = msgpack.packb({"observation": {"images": {"__ndarray__": True, "dtype": "<f4", "shape": [2, 2],
                                                      "data": b"\x00" * 12}}})
    with pytest.raises(wire.WireError, match=r"observation.images: 12 bytes do not fill shape \(2, 2\)") as err:
        wire.unpack(short)
    assert err.value.field == "observation.images"
    objects = msgpack.packb({"x": {"__ndarray__": True, "dtype": "|O", "shape": [1], "data": b"\x00" * 8}})
    with pytest.raises(wire.WireError, match="x: malformed array"):
        wire.unpack(objects)
    with pytest.raises(TypeError, match="do not travel"):
        wire.pack({"x": np.array(["a"], object)})
