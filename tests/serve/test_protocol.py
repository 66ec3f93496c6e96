import contextlib

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from openpi_client import msgpack_numpy

from tacvla import keys
from tacvla.serve.protocol import ProtocolError, pack, unpack, validate_observation
from tacvla.serve.testing import EchoPolicy

SPEC = EchoPolicy(state_dim=4, image_shape=(8, 8, 3)).metadata["observation_spec"]


def _valid() -> dict:
    return EchoPolicy(state_dim=4, image_shape=(8, 8, 3)).fake_observation(1.5)


def test_openpi_client_packs_what_we_decode_and_back():
    observation = _valid() | {keys.PROMPT: "grasp"}
    ours = unpack(msgpack_numpy.packb(observation))
    theirs = msgpack_numpy.unpackb(pack(observation))
    for decoded in (ours, theirs):
        assert decoded.keys() == observation.keys()
        for key, value in observation.items():
            np.testing.assert_array_equal(decoded[key], value)
            assert getattr(decoded[key], "dtype", None) == getattr(value, "dtype", None)
    assert unpack(msgpack_numpy.packb(np.float32(2.5))) == np.float32(2.5)


def test_decoded_arrays_are_writable_copies():
    array = unpack(pack({"a": np.arange(4, dtype=np.int16)}))["a"]
    array[0] = 7  # a read-only frombuffer view would raise here
    assert array.tolist() == [7, 1, 2, 3]


@pytest.mark.parametrize("dtype", ["|O", "|V8", "<M8[s]", "<c8", "not-a-dtype"])
def test_unsafe_or_unknown_dtypes_are_rejected(dtype):
    array = {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": dtype, b"shape": [1]}
    frame = msgpack.packb({"x": array})
    with pytest.raises(ProtocolError, match="dtype"):
        unpack(frame)


def test_data_length_must_match_shape():
    frame = msgpack.packb(
        {"x": {b"__ndarray__": True, b"data": b"\0" * 7, b"dtype": "<f4", b"shape": [2]}}
    )
    with pytest.raises(ProtocolError, match="7 bytes"):
        unpack(frame)


def test_text_and_garbage_frames_are_protocol_errors():
    with pytest.raises(ProtocolError, match="binary"):
        unpack("hello")
    with pytest.raises(ProtocolError, match="msgpack"):
        unpack(b"\xc1\xc1\xc1")


def test_validation_names_key_expected_and_got():
    observation = _valid()
    del observation[keys.TACTILE]
    with pytest.raises(ProtocolError, match=r"missing key 'observation.tactile'.*\[15, 8\]"):
        validate_observation(observation, SPEC)

    observation = _valid() | {keys.STATE: np.zeros(5, np.float32)}
    with pytest.raises(ProtocolError, match=r"'observation.state'.*shape \[4\], got \[5\]"):
        validate_observation(observation, SPEC)

    observation = _valid() | {keys.STATE: np.zeros(4, np.float64)}
    with pytest.raises(ProtocolError, match=r"'observation.state'.*float32, got <f8"):
        validate_observation(observation, SPEC)

    observation = _valid()
    observation[keys.TACTILE][0, 0] = np.nan
    with pytest.raises(ProtocolError, match=r"'observation.tactile'.*1 NaN"):
        validate_observation(observation, SPEC)

    observation = _valid() | {keys.STATE: [0.0] * 4}
    with pytest.raises(ProtocolError, match=r"'observation.state'.*got list"):
        validate_observation(observation, SPEC)

    with pytest.raises(ProtocolError, match=r"'prompt'.*str"):
        validate_observation(_valid() | {keys.PROMPT: 3}, SPEC)


def test_minus_one_in_the_spec_accepts_any_size_of_that_dimension():
    spec = {keys.FRONT_IMAGE: {"shape": [-1, -1, 3], "dtype": "uint8"}}
    for shape in [(8, 8, 3), (480, 640, 3)]:
        validate_observation({keys.FRONT_IMAGE: np.zeros(shape, np.uint8)}, spec)
    for shape in [(8, 8, 4), (8, 8)]:
        with pytest.raises(ProtocolError, match=r"expected shape \[-1, -1, 3\]"):
            validate_observation({keys.FRONT_IMAGE: np.zeros(shape, np.uint8)}, spec)


def test_prompt_defaults_and_unknown_keys_are_dropped():
    clean = validate_observation(_valid() | {"extra": 1}, SPEC, default_prompt="p")
    assert set(clean) == set(SPEC) | {keys.PROMPT}
    assert clean[keys.PROMPT] == "p"
    assert validate_observation(_valid() | {keys.PROMPT: "q"}, SPEC, "p")[keys.PROMPT] == "q"


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=256))
def test_fuzz_random_bytes_decode_or_fail_cleanly(payload):
    with contextlib.suppress(ProtocolError):
        validate_observation(unpack(payload), SPEC)


_dtype_strings = st.sampled_from(["<f4", "<f8", "|u1", "<i8", "|b1", "|O", ">f4", "<U3", "x"])
_shapes = st.lists(st.integers(-2, 16), max_size=10) | st.just([8, 8, 3]) | st.just([15, 8])
_arrays = st.fixed_dictionaries(
    {
        b"__ndarray__": st.just(True),
        b"dtype": _dtype_strings | st.integers(),
        b"shape": _shapes | st.text(max_size=3),
        b"data": st.binary(max_size=2048),
    }
)
_values = (
    _arrays | st.floats() | st.text(max_size=4) | st.none() | st.lists(st.integers(), max_size=3)
)


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.sampled_from([*SPEC, keys.PROMPT, "other"]), _values, max_size=6))
def test_fuzz_structured_requests_decode_or_fail_cleanly(request):
    try:
        payload = msgpack.packb(request)
    except (TypeError, ValueError, OverflowError):
        return
    try:
        clean = validate_observation(unpack(payload), SPEC)
    except ProtocolError:
        return
    for key, entry in SPEC.items():  # a success is a fully valid observation
        assert clean[key].shape == tuple(entry["shape"])
        assert clean[key].dtype == np.dtype(entry["dtype"])


_VALID_PAYLOAD = pack(_valid())


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.tuples(st.integers(0, len(_VALID_PAYLOAD) - 1), st.integers(0, 255)),
        min_size=1,
        max_size=8,
    )
)
def test_fuzz_corrupted_valid_requests_decode_or_fail_cleanly(edits):
    payload = bytearray(_VALID_PAYLOAD)
    for position, value in edits:
        payload[position] = value
    try:
        clean = validate_observation(unpack(bytes(payload)), SPEC)
    except ProtocolError:
        return
    assert all(np.isfinite(clean[key]).all() for key in SPEC)
