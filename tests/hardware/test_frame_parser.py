import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tacvla.hardware.fake_device import FakeTactileDevice
from tacvla.hardware.tactile_serial import LAYOUTS, FrameParser, PadLayout

SHAPE = (15, 8)


def _frames(count: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, SHAPE, dtype=np.uint8) for _ in range(count)]


def _wire(frames) -> bytes:
    return b"".join(FakeTactileDevice.encode(f) for f in frames)


def test_parses_what_the_firmware_format_sends():
    frames = _frames(3)
    parsed = FrameParser(SHAPE).feed(_wire(frames))
    assert len(parsed) == 3
    for got, sent in zip(parsed, frames, strict=True):
        assert got.dtype == np.uint8
        np.testing.assert_array_equal(got, sent)


def test_accepts_bare_newlines_tabs_and_repeated_blank_lines():
    frame = _frames(1)[0]
    text = "\n".join("\t".join(map(str, row)) for row in frame) + "\n\n\n\n"
    (parsed,) = FrameParser(SHAPE).feed(text.encode())
    np.testing.assert_array_equal(parsed, frame)


@pytest.mark.parametrize(
    ("corruption", "reason"),
    [
        (lambda rows: [rows[0].rsplit(" ", 1)[0], *rows[1:]], "short row"),
        (lambda rows: [rows[0] + " 1", *rows[1:]], "long row"),
        (lambda rows: [*rows, rows[0]], "too many rows"),
        (lambda rows: rows[:-1], "too few rows"),
        (lambda rows: ["300 " + rows[0][rows[0].index(" ") + 1 :], *rows[1:]], "value above 255"),
        (lambda rows: ["\xff\xfe" + rows[0], *rows[1:]], "garbage"),
        (lambda rows: [rows[0].replace(" ", " x ", 1), *rows[1:]], "garbage"),
    ],
)
def test_bad_frames_are_dropped_and_counted_and_the_next_one_is_kept(corruption, reason):
    bad, good = _frames(2)
    rows = FakeTactileDevice.encode(bad).decode("latin-1").split("\r\n")[: SHAPE[0]]
    wire = ("\r\n".join(corruption(rows)) + "\r\n\r\n").encode("latin-1") + _wire([good])
    parser = FrameParser(SHAPE)
    parsed = parser.feed(wire)
    assert len(parsed) == 1
    np.testing.assert_array_equal(parsed[0], good)
    assert parser.dropped == {reason: 1}


def test_joining_mid_frame_drops_only_the_partial_frame():
    wire = _wire(_frames(3))
    parser = FrameParser(SHAPE)
    parsed = parser.feed(wire[len(wire) // 6 :])  # somewhere inside the first frame
    assert len(parsed) == 2 and sum(parser.dropped.values()) == 1


def test_a_flood_without_newlines_stays_bounded():
    parser = FrameParser(SHAPE)
    for _ in range(100):
        parser.feed(b"7" * 1000)
        assert len(parser._buffer) <= parser.max_line_bytes
    frames = _frames(2)
    parsed = parser.feed(b"\r\n\r\n" + _wire(frames))
    assert len(parsed) == 2 and parser.dropped == {"overlong line": 1}


def test_a_good_frame_survives_a_long_partial_line_in_the_same_read():
    # issue 11: the overlong tail of one read used to spoil the frame the read completed
    frame, after = _frames(2)
    parser = FrameParser(SHAPE)
    parsed = parser.feed(_wire([frame]) + b"9" * (parser.max_line_bytes + 1))
    assert len(parsed) == 1 and np.array_equal(parsed[0], frame)
    assert parser.feed(b"\r\n\r\n" + _wire([after]))[0].tolist() == after.tolist()
    assert parser.dropped == {"overlong line": 1}  # the flood's own frame, counted once


def test_a_spliced_frame_is_a_documented_limit():
    # Bytes lost from row 10 of one frame to row 10 of the next: the first 10 rows of one
    # frame, the last 5 of the next. No statistic tells it from a real frame at an acceptable
    # false-alarm rate (benchmarks/tactile_splice.py), so it is neither dropped nor counted.
    first, second = _frames(2)
    wire = b"".join(FakeTactileDevice.encode(f) for f in (first, second))
    lines = wire.split(b"\n")
    spliced = b"\n".join(lines[:10] + lines[16 + 10 :]) + b"\n"
    parsed = FrameParser(SHAPE).feed(spliced)
    expected = np.concatenate([first[:10], second[10:]])
    assert len(parsed) == 1 and np.array_equal(parsed[0], expected)  # accepted, as documented


@settings(max_examples=100, deadline=None)
@given(st.lists(st.integers(0, 5000), max_size=20), st.integers(0, 2**16))
def test_any_chunking_of_the_stream_gives_the_same_frames(cuts, seed):
    frames = _frames(4, seed)
    wire = _wire(frames)
    parser, parsed, start = FrameParser(SHAPE), [], 0
    for cut in [*sorted(c % (len(wire) + 1) for c in cuts), len(wire)]:
        parsed += parser.feed(wire[start:cut])
        start = cut
    assert len(parsed) == len(frames)
    for got, sent in zip(parsed, frames, strict=True):
        np.testing.assert_array_equal(got, sent)


# Junk that carries digits can turn one valid frame into another ("12" -> "112", or a row
# pushed into a fresh frame): plain ASCII frames have no checksum, so no parser can tell.
# Junk of other bytes (with whitespace) must never yield a frame that was not sent.
_DIGITS = frozenset(b"0123456789")
_WHITESPACE = frozenset(b" \t\r\n")
_JUNK = st.binary(min_size=1, max_size=12).filter(
    lambda b: not set(b) & _DIGITS and not set(b) <= _WHITESPACE
)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 10**6), _JUNK), max_size=6))
def test_garbage_anywhere_never_crashes_and_never_invents_a_frame(insertions):
    frames = _frames(5)
    wire = bytearray(_wire(frames))
    for position, junk in insertions:
        position %= len(wire) + 1
        wire[position:position] = junk
    parser = FrameParser(SHAPE)
    parsed = parser.feed(bytes(wire))
    sent = {f.tobytes() for f in frames}
    assert all(p.shape == SHAPE and p.tobytes() in sent for p in parsed)
    assert len(parsed) >= len(frames) - len(insertions) - 1  # a junk insert spoils <= 2 frames


def test_layouts_remap_the_device_grid():
    device = np.arange(16 * 16, dtype=np.uint8).reshape(16, 16)
    np.testing.assert_array_equal(LAYOUTS["vitac-16x16"].remap(device), device[:15, :8])

    flipped = np.arange(120).reshape(15, 8)[::-1].copy()  # a pad mounted upside down
    flipped[0, 0] = -1  # an unwired taxel
    layout = PadLayout(taxel_map=tuple(map(tuple, flipped.tolist())))
    pad_device = np.arange(120, dtype=np.uint8).reshape(15, 8)
    remapped = layout.remap(pad_device)
    np.testing.assert_array_equal(remapped[1:], pad_device[::-1][1:])
    assert remapped[0, 0] == 0 and remapped[0, 1] == pad_device[14, 1]


def test_bad_layouts_are_rejected():
    with pytest.raises(ValueError, match="does not fit"):
        PadLayout(device_shape=(8, 15))
    with pytest.raises(ValueError, match="taxel_map: expected shape"):
        PadLayout(taxel_map=((0, 1),))
    with pytest.raises(ValueError, match="taxel_map: expected indices"):
        PadLayout(taxel_map=tuple((120,) * 8 for _ in range(15)))
