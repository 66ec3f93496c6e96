"""`check_structure`: a msgpack message's shape read from its headers, before decoding."""

from __future__ import annotations

import re

import msgpack
import numpy as np
import pytest

from tacvla.serve.protocol import ProtocolError, pack
from tacvla.serve.structure import MessageLimits, check_structure
from tacvla.serve.testing import EchoPolicy


@pytest.mark.parametrize(
    "value",
    [0, -1, 2**40, -(2**40), 1.5, None, True, "text", b"bytes", [1, [2, "x"]], {1: 2},
     {b"key": {"inner": [1.0, 2]}}, msgpack.ExtType(5, b"abc"), "é" * 100],
)  # fmt: skip
def test_everything_msgpack_writes_is_walked(value):
    check_structure(msgpack.packb(value, use_bin_type=True))


def test_a_real_observation_passes_whatever_its_image_size():
    observation = EchoPolicy(image_shape=(480, 640, 3)).fake_observation(1.0)
    check_structure(pack({**observation, "prompt": "Twist the object 90 degrees."}))


@pytest.mark.parametrize(
    ("message", "expected"),
    [
        ({f"k{i}": 0 for i in range(65)}, "observation: a map of 65 keys; at most 64"),
        ({"state": list(range(65))}, "observation['state']: a list of 65 items; at most 64"),
        ({"a": {"b": {"c": [[[[[[1]]]]]]}}}, "observation['a']['b']['c']: nested deeper"),
        ({"prompt": "x" * 8001}, "observation['prompt']: a string of 8001 bytes"),
        ({"x" * 8001: 1}, "observation (a key): a string of 8001 bytes"),
        ([[0] * 64 for _ in range(64)], "more than 4096 objects"),
    ],
)
def test_limits_name_where_and_the_sizes(message, expected):
    with pytest.raises(ProtocolError, match=re.escape(expected)):
        check_structure(msgpack.packb(message, use_bin_type=True))


def test_limits_are_configurable():
    message = msgpack.packb({"a": [1, 2, 3]})
    check_structure(message, MessageLimits(max_list_items=3))
    with pytest.raises(ProtocolError, match="list of 3 items; at most 2"):
        check_structure(message, MessageLimits(max_list_items=2))


@pytest.mark.parametrize(
    ("payload", "expected"),
    [
        (pack({"a": np.zeros(4)})[:-1], "truncated"),
        (msgpack.packb({"a": 1}) + b"\x00", "1 bytes after the end"),
        (b"\xc1", "byte 0xc1"),
        (b"", "truncated"),
        (b"\xdf\xff\xff\xff\xff", "map of 4294967295 keys"),  # a header promising 4 G keys
    ],
)
def test_malformed_messages(payload, expected):
    with pytest.raises(ProtocolError, match=expected):
        check_structure(payload)
