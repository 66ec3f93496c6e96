"""A msgpack message's shape, read from its headers before anything is decoded.

`msgpack.unpackb` builds every object it reads: a map with a million keys costs half a
second of the event loop (it holds the GIL throughout) before any validation can look at
it, and a 7 MiB string is copied and UTF-8 decoded whole. `check_structure` walks the type
headers only (a binary payload, such as an image, is stepped over in O(1)) and refuses a
message whose maps, lists, strings, nesting or element count exceed `MessageLimits`, naming
where (`observation['prompt']`) and the sizes, never the content. A real observation (a
few cameras, state, tactile, prompt) has ~60 objects, so the walk costs tens of
microseconds.

msgpack format reference: https://github.com/msgpack/msgpack/blob/master/spec.md
"""

from __future__ import annotations

import dataclasses
import struct

from tacvla.serve.protocol import MAX_PROMPT_CHARS, ProtocolError


@dataclasses.dataclass(frozen=True)
class MessageLimits:
    """What one request may contain. An observation is a map of a few keys whose arrays
    are msgpack-numpy maps of 3-5 fields with a shape list of at most 8 ints."""

    max_map_keys: int = 64
    max_list_items: int = 64
    max_depth: int = 8
    max_elements: int = 4096
    """objects of any kind (maps, lists, strings, numbers), counted before decoding"""
    max_string_bytes: int = 4 * MAX_PROMPT_CHARS  # UTF-8 needs at most 4 bytes a character


DEFAULT_LIMITS = MessageLimits()

# First byte -> (size of the length field, extra fixed bytes) for str / bin / ext.
_STR = {0xD9: 1, 0xDA: 2, 0xDB: 4}
_BIN = {0xC4: 1, 0xC5: 2, 0xC6: 4}
_EXT = {0xC7: 1, 0xC8: 2, 0xC9: 4}  # followed by one type byte
_FIXED = {  # scalars: first byte -> bytes after it
    0xC0: 0, 0xC2: 0, 0xC3: 0,  # nil, false, true
    0xCA: 4, 0xCB: 8,  # float 32 / 64
    0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8,  # uint 8..64
    0xD0: 1, 0xD1: 2, 0xD2: 4, 0xD3: 8,  # int 8..64
    0xD4: 2, 0xD5: 3, 0xD6: 5, 0xD7: 9, 0xD8: 17,  # fixext 1..16 (+ type byte)
}  # fmt: skip
_MAP_LEN = {0xDE: 2, 0xDF: 4}
_ARRAY_LEN = {0xDC: 2, 0xDD: 4}
_UINT = {1: ">B", 2: ">H", 4: ">I"}
_KEY_CHARS = 40  # a key is named in an error only this far


def check_structure(payload: bytes, limits: MessageLimits = DEFAULT_LIMITS) -> None:
    """Raise `ProtocolError` if `payload` is not one complete msgpack object within
    `limits`. Reads headers only; allocates nothing per element."""
    data = memoryview(payload)
    end = len(data)
    pos = elements = 0
    # Open containers: [objects still to read, is_map, key it is the value of]; a map
    # holds 2 * keys objects, and it expects a key when that count is even.
    stack: list[list] = []
    last_key: str | None = None  # the key of the value being read, in the innermost map

    def length(size: int, offset: int) -> int:
        if offset + size > end:
            raise ProtocolError(f"not a valid msgpack message: truncated at byte {offset}")
        return int(struct.unpack_from(_UINT[size], data, offset)[0])

    while True:
        if pos >= end:
            raise ProtocolError(f"not a valid msgpack message: truncated at byte {pos}")
        elements += 1
        if elements > limits.max_elements:
            raise ProtocolError(
                f"the message holds more than {limits.max_elements} objects (maps, lists, "
                "strings, numbers); an observation needs about a hundred"
            )
        in_map = bool(stack) and stack[-1][1]
        is_key = in_map and stack[-1][0] % 2 == 0
        path = "".join(f"[{frame[2]!r}]" for frame in stack if frame[2] is not None)
        if is_key:
            where = f"observation{path} (a key)"
        elif in_map and last_key is not None:
            where = f"observation{path}[{last_key!r}]"
        else:
            where = f"observation{path}"

        first = data[pos]
        container: tuple[bool, int] | None = None  # (is_map, item count)
        key_bytes: tuple[int, int] | None = None  # (start, length) of a str / bin
        if first <= 0x7F or first >= 0xE0:  # positive / negative fixint
            pos += 1
        elif 0x80 <= first <= 0x8F:
            container, pos = (True, first & 0x0F), pos + 1
        elif 0x90 <= first <= 0x9F:
            container, pos = (False, first & 0x0F), pos + 1
        elif first in _MAP_LEN:
            size = _MAP_LEN[first]
            container, pos = (True, length(size, pos + 1)), pos + 1 + size
        elif first in _ARRAY_LEN:
            size = _ARRAY_LEN[first]
            container, pos = (False, length(size, pos + 1)), pos + 1 + size
        elif 0xA0 <= first <= 0xBF or first in _STR:
            if first in _STR:
                size = _STR[first]
                count, start = length(size, pos + 1), pos + 1 + size
            else:
                count, start = first & 0x1F, pos + 1
            if count > limits.max_string_bytes:
                raise ProtocolError(
                    f"{where}: a string of {count} bytes; at most {limits.max_string_bytes} "
                    f"accepted (prompts are at most {MAX_PROMPT_CHARS} characters)"
                )
            key_bytes, pos = (start, count), start + count
        elif first in _BIN:  # array payloads: stepped over, whatever their size
            size = _BIN[first]
            count, start = length(size, pos + 1), pos + 1 + size
            key_bytes, pos = (start, count), start + count
        elif first in _EXT:
            size = _EXT[first]
            pos += 1 + size + 1 + length(size, pos + 1)
        elif first in _FIXED:
            pos += 1 + _FIXED[first]
        else:  # 0xC1 is never used
            raise ProtocolError(f"not a valid msgpack message: byte 0x{first:02x} at {pos}")
        if pos > end:
            raise ProtocolError(f"not a valid msgpack message: truncated at byte {end}")

        if stack:
            stack[-1][0] -= 1
        if is_key:
            last_key = None
            if key_bytes is not None:
                start, count = key_bytes
                raw = bytes(data[start : start + min(count, _KEY_CHARS)])
                last_key = raw.decode("utf-8", errors="replace")
        if container is not None:
            is_map, count = container
            limit = limits.max_map_keys if is_map else limits.max_list_items
            if count > limit:
                kind, items = ("map", "keys") if is_map else ("list", "items")
                raise ProtocolError(
                    f"{where}: a {kind} of {count} {items}; at most {limit} accepted"
                )
            if len(stack) >= limits.max_depth:
                raise ProtocolError(f"{where}: nested deeper than {limits.max_depth} levels")
            stack.append([2 * count if is_map else count, is_map, last_key if in_map else None])
            last_key = None
        while stack and stack[-1][0] == 0:  # close every container now complete
            stack.pop()
            last_key = None
        if not stack:
            break
    if pos != end:
        raise ProtocolError(
            f"not a valid msgpack message: {end - pos} bytes after the end of the object"
        )
