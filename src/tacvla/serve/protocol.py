"""The wire format robots already speak: openpi-client's msgpack-numpy, plus validation.

An array travels as a msgpack map `{b"__ndarray__": True, b"data": <bytes>, b"dtype":
"<f4", b"shape": [H, W, 3]}` and a numpy scalar as `{b"__npgeneric__": True, b"data",
b"dtype"}` (openpi_client.msgpack_numpy; its keys are msgpack *bin* values, which is why
the packer below writes bytes keys). Unlike openpi_client's decoder, ours never trusts the
sender: object/void/datetime dtypes, a `data` length that disagrees with `shape`, absurd
ranks and anything msgpack itself rejects become a `ProtocolError` with a readable message.

`validate_observation` then checks a decoded request against the policy's
`observation_spec` (key -> {"shape": [..], "dtype": "float32"}, where a -1 dimension
accepts any size, e.g. images a policy resizes itself) before the policy sees it.
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import numpy.typing as npt

from tacvla import keys

# Plain numeric kinds only: b(ool), i(nt), u(nsigned), f(loat). Object arrays could smuggle
# pickles, structured/void and datetime arrays have no use on this wire.
_ALLOWED_KINDS = frozenset("biuf")
_MAX_RANK = 8
_NDARRAY, _NPGENERIC = "__ndarray__", "__npgeneric__"
# Prefixes of the error text frames the server sends (the client raises on any text frame).
OBSERVATION_ERROR = "ObservationError"  # the request was wrong; fix it and send again
INTERNAL_ERROR = "InternalError"  # the policy failed; the server logged the traceback
MODEL_OUTPUT_ERROR = "ModelOutputError"  # the model produced non-finite actions
SERVER_BUSY = "ServerBusy"  # queued requests hold the server's byte budget; retry later


API_KEY_ENV = "TACVLA_API_KEY"
# Task prompts are ~100 characters and every model reads at most a few hundred tokens, so a
# longer prompt is a mistake or an attack; checking costs nothing, tokenizing 7 MiB a second.
MAX_PROMPT_CHARS = 2000
MAX_ERROR_CHARS = 500  # error text frames name keys and sizes, never echo the request


def resolve_api_key(api_key: str | None, api_key_file: str | Path | None) -> str | None:
    """The key from `--api-key`, else `--api-key-file` (its first line), else the
    `TACVLA_API_KEY` environment variable; None when none is given. The file and the
    variable keep the key out of `ps` and shell history; `--api-key` does not."""
    if api_key:
        return api_key
    if api_key_file is not None:
        lines = Path(api_key_file).read_text().splitlines()
        if not lines or not lines[0].strip():
            raise ValueError(f"--api-key-file {api_key_file}: the file holds no key")
        return lines[0].strip()
    return os.environ.get(API_KEY_ENV) or None


class ProtocolError(ValueError):
    """A request that cannot be decoded or does not match the observation spec."""


def _field(obj: Mapping[Any, Any], name: str) -> Any:
    """A msgpack-numpy field; openpi packs bytes keys, other languages send str keys."""
    if name.encode() in obj:
        return obj[name.encode()]
    if name in obj:
        return obj[name]
    raise ProtocolError(f"msgpack-numpy map lacks the {name!r} field")


def _decode_dtype(raw: Any) -> np.dtype:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    if not isinstance(raw, str):
        raise ProtocolError(f"dtype must be a string like '<f4', got {type(raw).__name__}")
    try:
        dtype = np.dtype(raw)
    except (TypeError, ValueError) as exc:
        raise ProtocolError(f"unknown dtype {raw!r}") from exc
    if dtype.kind not in _ALLOWED_KINDS or dtype.fields is not None or dtype.subdtype:
        raise ProtocolError(f"dtype {raw!r} is not allowed (only bool, int, uint, float)")
    return dtype


def _decode_ndarray(obj: Mapping[Any, Any]) -> np.ndarray:
    dtype = _decode_dtype(_field(obj, "dtype"))
    shape = _field(obj, "shape")
    data = _field(obj, "data")
    if not isinstance(shape, (list, tuple)) or len(shape) > _MAX_RANK:
        raise ProtocolError(f"shape must be a list of at most {_MAX_RANK} ints, got {shape!r}")
    if not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape):
        raise ProtocolError(f"shape must hold non-negative ints, got {shape!r}")
    if not isinstance(data, bytes):
        raise ProtocolError(f"array data must be bytes, got {type(data).__name__}")
    expected = math.prod(shape) * dtype.itemsize
    if len(data) != expected:
        raise ProtocolError(
            f"array data holds {len(data)} bytes but shape {list(shape)} of {dtype.str} "
            f"needs {expected}"
        )
    # Copy: frombuffer views are read-only, and torch warns on (and may not) share them.
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()


def _decode_generic(obj: Mapping[Any, Any]) -> np.generic:
    dtype = _decode_dtype(_field(obj, "dtype"))
    data = _field(obj, "data")
    if not isinstance(data, (bool, int, float)):
        raise ProtocolError(f"numpy scalar data must be a number, got {data!r}")
    try:
        return dtype.type(data)
    except (OverflowError, ValueError) as exc:
        raise ProtocolError(f"numpy scalar {data!r} does not fit {dtype.str}") from exc


def _object_hook(obj: dict[Any, Any]) -> Any:
    if _NDARRAY.encode() in obj or _NDARRAY in obj:
        return _decode_ndarray(obj)
    if _NPGENERIC.encode() in obj or _NPGENERIC in obj:
        return _decode_generic(obj)
    return obj


def _encode_default(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind not in _ALLOWED_KINDS:
        raise TypeError(f"cannot send dtype {obj.dtype} over msgpack-numpy")
    if isinstance(obj, np.ndarray):
        obj = np.ascontiguousarray(obj)
        return {
            b"__ndarray__": True,
            b"data": obj.tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": list(obj.shape),
        }
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot send {type(obj).__name__} over msgpack-numpy")


def pack(obj: Any) -> bytes:
    """Encode a (nested) dict of numpy arrays, scalars, str, numbers for the wire."""
    return msgpack.packb(obj, default=_encode_default, use_bin_type=True)


def unpack(payload: str | bytes) -> Any:
    """Decode one message; raises `ProtocolError` on anything malformed or unsafe."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"expected a binary msgpack frame, got {type(payload).__name__}")
    try:
        # strict_map_key=False: openpi's own maps use bytes keys.
        return msgpack.unpackb(payload, object_hook=_object_hook, raw=False, strict_map_key=False)
    except ProtocolError:
        raise
    except Exception as exc:  # msgpack raises many types (ExtraData, StackError, ...)
        raise ProtocolError(f"not a valid msgpack message: {type(exc).__name__}: {exc}") from exc


def observation_spec_entry(shape: tuple[int, ...], dtype: npt.DTypeLike) -> dict[str, Any]:
    """One `observation_spec` value: {"shape": [..], "dtype": "float32"}."""
    return {"shape": list(shape), "dtype": np.dtype(dtype).name}


def validate_observation(
    observation: Any, spec: Mapping[str, Mapping[str, Any]], default_prompt: str | None = None
) -> dict[str, Any]:
    """Check a decoded request against `observation_spec` and return what the policy sees.

    Every spec key must be present with exactly the spec's shape and dtype (no silent
    casts: a float64 state is usually a bug on the robot side) and, for floats, finite.
    `keys.PROMPT` is optional (the server's prompt fills in) and must be a str. Keys not in
    the spec are dropped, as openpi's server ignores them. Raises `ProtocolError` naming the
    key, what was expected and what came in.
    """
    if not isinstance(observation, Mapping):
        raise ProtocolError(f"observation must be a map, got {type(observation).__name__}")
    clean: dict[str, Any] = {}
    for key, entry in spec.items():
        if key == keys.PROMPT:
            continue
        if key not in observation:
            # A few key names and the count: a map with a million keys gets a short reply.
            shown = [str(name)[:40] for name in itertools.islice(observation, 10)]
            raise ProtocolError(
                f"missing key {key!r} (expected shape {list(entry['shape'])}, dtype "
                f"{entry['dtype']}); got {len(observation)} keys, among them {shown}"
            )
        value = observation[key]
        if not isinstance(value, np.ndarray):
            raise ProtocolError(
                f"{key!r}: expected a numpy array of shape {list(entry['shape'])}, got "
                f"{type(value).__name__}"
            )
        expected_shape, expected_dtype = tuple(entry["shape"]), np.dtype(entry["dtype"])
        if len(value.shape) != len(expected_shape) or any(
            want not in (-1, got) for want, got in zip(expected_shape, value.shape, strict=True)
        ):
            raise ProtocolError(
                f"{key!r}: expected shape {list(expected_shape)}, got {list(value.shape)}"
            )
        if value.dtype != expected_dtype:
            raise ProtocolError(
                f"{key!r}: expected dtype {expected_dtype.name}, got {value.dtype.str} "
                f"(cast with .astype(np.{expected_dtype.name}))"
            )
        if value.dtype.kind == "f" and not np.isfinite(value).all():
            bad = int(np.size(value) - np.isfinite(value).sum())
            raise ProtocolError(f"{key!r}: expected finite values, got {bad} NaN/inf entries")
        clean[key] = value
    prompt = observation.get(keys.PROMPT, default_prompt)
    if prompt is not None:
        if not isinstance(prompt, str):
            raise ProtocolError(f"{keys.PROMPT!r}: expected str, got {type(prompt).__name__}")
        if len(prompt) > MAX_PROMPT_CHARS:  # refused before the tokenizer spends time on it
            raise ProtocolError(
                f"{keys.PROMPT!r}: expected at most {MAX_PROMPT_CHARS} characters, "
                f"got {len(prompt)}"
            )
        clean[keys.PROMPT] = prompt
    return clean
