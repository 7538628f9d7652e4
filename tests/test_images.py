"""Image headers of a Step (common/images.py): every JPEG marker and PNG chunk layout parsed right, lying
headers refused before OpenCV decodes, OpenCV's own pixel limit as a second guard, peak memory bounded."""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pvp4real.common import hostile, images
from pvp4real.common import protocol as p
from pvp4real.common.hostile import jpeg_segments, png16, png_chunk

RNG = np.random.default_rng(3)
RGB = RNG.integers(0, 256, (84, 84, 3), dtype=np.uint8)


def jpeg(img: np.ndarray = RGB, *params: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(img[..., ::-1]), list(params))
    assert ok
    return buf.tobytes()


def reference(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]


def with_segment(data: bytes, at: int, extra: bytes) -> bytes:
    """The JPEG with `extra` inserted before its marker segment number `at` (1 = the first after SOI)."""
    segments = jpeg_segments(data)
    return b"".join(segments[:at]) + extra + b"".join(segments[at:])


def refused(data: bytes, codec: str = "jpeg") -> str:
    with pytest.raises(p.DecodeError) as info:
        images.decode_image("rgb" if codec == "jpeg" else "depth", codec, data)
    return str(info.value)


# ---------------------------------------------------------------------------------------------------
# JPEG


def test_the_tem_bypass_is_refused_before_decoding() -> None:
    """The issue's 644-byte case: TEM has no length; an old parser read two bytes as one and skipped the real
    16384x16384 frame header to an 8x8 decoy in a comment. Now: garbage after TEM is a corrupt stream."""
    data = hostile.tem_jpeg()
    assert len(data) < 1000
    assert "corrupt JPEG marker stream at byte 4" in refused(data)
    # without the decoy: TEM is skipped as the standalone marker it is, and the real frame is seen
    segments = jpeg_segments(jpeg())
    sof = next(i for i, s in enumerate(segments) if s[1] == 0xC0)
    segments[sof] = segments[sof][:5] + struct.pack(">HH", 16384, 16384) + segments[sof][9:]
    assert "16384x16384 exceeds 512" in refused(segments[0] + b"\xff\x01" + b"".join(segments[1:]))


@pytest.mark.parametrize("marker", [0x01, *range(0xD0, 0xD8)])
def test_standalone_markers_before_the_frame_are_skipped_without_a_length(marker: int) -> None:
    data = with_segment(jpeg(), 2, bytes([0xFF, marker]))
    assert images.jpeg_size(data) == (84, 84)
    np.testing.assert_array_equal(images.decode_image("rgb", "jpeg", data), reference(data))


def test_fill_bytes_before_markers_are_skipped() -> None:
    segments = jpeg_segments(jpeg())
    data = b"".join([segments[0], b"\xff" * 5, *segments[1:4], b"\xff" * 300, *segments[4:]])
    assert images.jpeg_size(data) == (84, 84)
    np.testing.assert_array_equal(images.decode_image("rgb", "jpeg", data), reference(jpeg()))


@pytest.mark.parametrize("marker", sorted(images.JPEG_SOF_OTHER))
def test_every_other_sof_is_read_and_refused_before_decoding(marker: int) -> None:
    segments = jpeg_segments(jpeg())
    sof = next(i for i, s in enumerate(segments) if s[1] == 0xC0)
    segments[sof] = b"\xff" + bytes([marker]) + segments[sof][2:5] + struct.pack(">HH", 16384, 16384) \
        + segments[sof][9:]
    assert f"SOF{marker - 0xC0} (16384x16384) is not baseline" in refused(b"".join(segments))


@pytest.mark.parametrize("marker", [0xC4, 0xC8, 0xCC])
def test_dht_jpg_dac_are_no_frame_headers(marker: int) -> None:
    segments = jpeg_segments(jpeg())
    sof = next(i for i, s in enumerate(segments) if s[1] == 0xC0)
    segments[sof] = b"\xff" + bytes([marker]) + segments[sof][2:]
    assert "scan before its frame header" in refused(b"".join(segments))


def test_extended_sequential_sof1_is_read_like_baseline() -> None:
    segments = jpeg_segments(jpeg())
    sof = next(i for i, s in enumerate(segments) if s[1] == 0xC0)
    segments[sof] = b"\xff\xc1" + segments[sof][2:]
    data = b"".join(segments)
    assert images.jpeg_size(data) == (84, 84)
    np.testing.assert_array_equal(images.decode_image("rgb", "jpeg", data), reference(jpeg()))


def test_progressive_jpeg_decodes_and_too_many_scans_are_refused() -> None:
    data = jpeg(RGB, cv2.IMWRITE_JPEG_PROGRESSIVE, 1)
    assert data.count(b"\xff\xda") == 10
    np.testing.assert_array_equal(images.decode_image("rgb", "jpeg", data), reference(data))
    padded = with_segment(data, 1, b"".join(b"\xff\xfe\x00\x04\xff\xda" for _ in range(30)))  # COMs holding FF DA
    assert "40 scans exceeds 32" in refused(padded)


def test_restart_markers_and_stuffed_bytes_in_the_entropy_data_decode() -> None:
    data = jpeg(RGB, cv2.IMWRITE_JPEG_RST_INTERVAL, 1)
    scan = jpeg_segments(data)[-1]
    assert sum(scan.count(bytes([0xFF, 0xD0 + i])) for i in range(8)) > 20 and b"\xff\x00" in scan
    np.testing.assert_array_equal(images.decode_image("rgb", "jpeg", data), reference(data))


def test_grey_jpeg_is_decoded_to_the_declared_size_in_three_channels() -> None:
    _, buf = cv2.imencode(".jpg", RGB[..., 0])
    out = images.decode_image("rgb", "jpeg", buf.tobytes())
    assert out.shape == (84, 84, 3) and out.dtype == np.uint8


@pytest.mark.parametrize(("mutate", "reason"), [
    (lambda d: d[:2] + b"\xff\xd8" + d[2:], "0xD8 before the first scan"),
    (lambda d: d[:2] + b"\xff\xd9" + d[2:], "0xD9 before the first scan"),
    (lambda d: d[:2] + b"\xff\x00" + d[2:], "0x00 before the first scan"),
    (lambda d: d[:2] + b"\xff\xfe\xff\xff" + d[2:], "overruns the data"),
    (lambda d: d[:2] + b"\xff\xfe\x00\x01" + d[2:], "overruns the data"),
    (lambda d: d[:2] + b"\xff\x01" * 70 + d[2:], "more than 64 markers"),
    (lambda d: d[:40], "overruns the data"),
    (lambda d: d[:2], "truncated before its first scan"),
])
def test_malformed_marker_streams_are_refused(mutate: object, reason: str) -> None:
    assert reason in refused(mutate(jpeg()))  # type: ignore[operator]


@pytest.mark.parametrize(("body", "reason"), [
    (struct.pack(">BHHB", 12, 84, 84, 3) + b"\x01\x11\x00\x02\x11\x01\x03\x11\x01", "8-bit with 1 or 3"),
    (struct.pack(">BHHB", 8, 84, 84, 4) + b"\x01\x11\x00" * 4, "8-bit with 1 or 3"),
    (struct.pack(">BHHB", 8, 84, 84, 3) + b"\x01\x51\x00\x02\x11\x01\x03\x11\x01", "sampling factors"),
    (struct.pack(">BHHB", 8, 0, 84, 3) + b"\x01\x11\x00\x02\x11\x01\x03\x11\x01", "84x0 exceeds 512"),
])
def test_frame_header_fields_are_checked(body: bytes, reason: str) -> None:
    segments = jpeg_segments(jpeg())
    sof = next(i for i, s in enumerate(segments) if s[1] == 0xC0)
    segments[sof] = b"\xff\xc0" + (2 + len(body)).to_bytes(2, "big") + body
    assert reason in refused(b"".join(segments))


# ---------------------------------------------------------------------------------------------------
# PNG

DEPTH = RNG.uniform(0.2, 8.0, (84, 84)).astype(np.float32)


def png_chunks(data: bytes) -> list[bytes]:
    out, pos = [], 8
    while pos < len(data):
        length = int.from_bytes(data[pos : pos + 4], "big")
        out.append(data[pos : pos + 12 + length])
        pos += 12 + length
    return out


def split_idat(data: bytes, size: int) -> list[bytes]:
    """The PNG's chunks with its image data cut into IDAT chunks of `size` bytes."""
    chunks = png_chunks(data)
    stream = b"".join(c[8:-4] for c in chunks if c[4:8] == b"IDAT")
    idats = [png_chunk(b"IDAT", stream[i : i + size]) for i in range(0, len(stream), size)]
    return [chunks[0], *idats, chunks[-1]]


def test_depth_png_split_into_many_idat_chunks_decodes() -> None:
    data = images.encode_image("png16", DEPTH, 90)
    many = b"\x89PNG\r\n\x1a\n" + b"".join(split_idat(data, 16))
    assert len(png_chunks(many)) > 300
    whole = images.decode_image("depth", "png16", data)
    np.testing.assert_array_equal(images.decode_image("depth", "png16", many), whole)


def test_ancillary_chunks_are_skipped() -> None:
    extra = [png_chunk(b"tEXt", b"Comment\0robot"), png_chunk(b"pHYs", b"\0" * 9)]
    assert images.png_size(png16(84, 84, extra=extra)) == (84, 84)


@pytest.mark.parametrize(("make", "reason"), [
    (lambda: png16(60000, 60000, idat=b""), "60000x60000 exceeds 512"),
    (lambda: png16(84, 2**31 - 1, idat=b""), "exceeds 512"),
    pytest.param(hostile.png_inflate_bomb, "does not inflate to exactly 14196 bytes", marks=pytest.mark.slow),
    (lambda: png16(84, 84, idat=zlib.compress(b"\0" * 100)), "does not inflate to exactly"),
    (lambda: png16(84, 84, idat=zlib.compress(b"\0" * 14196) + b"junk"), "does not inflate to exactly"),
    (lambda: png16(84, 84, idat=b"not zlib"), "not a zlib stream"),
    (lambda: png16(84, 84, extra=[png_chunk(b"tEXt", b"x")] * 1100), "more than 1024 chunks"),
    (lambda: png16(84, 84, extra=[png_chunk(b"zTXt", b"k\0\0" + zlib.compress(b"x" * 10**6))]), "compressed"),
    (lambda: png16(84, 84, extra=[png_chunk(b"iCCP", b"k\0\0")]), "compressed"),
    (lambda: png16(84, 84, extra=[png_chunk(b"PLTE", b"\0" * 3)]), "critical chunk"),
    (lambda: png16(84, 84, extra=[png_chunk(b"IHDR", b"\0" * 13)]), "exactly one IHDR"),
    (lambda: png16(84, 84) + png_chunk(b"tEXt", b"x"), "data after IEND"),
    (lambda: png16(84, 84)[:-12], "no IEND"),
    (lambda: b"\x89PNG\r\n\x1a\n" + png_chunks(png16(84, 84))[1], "exactly one IHDR, first"),
    (lambda: b"\x89PNG\r\n\x1a\n" + b"\x7f\xff\xff\xffIHDR" + b"\0" * 20, "overruns"),
])
def test_png_layouts_that_lie_are_refused_before_decoding(make: object, reason: str) -> None:
    assert reason in refused(make(), "png16")  # type: ignore[operator]


def test_png_chunk_crc_is_checked_and_header_fields_too() -> None:
    data = bytearray(png16(84, 84))
    data[30] ^= 1  # inside the IDAT chunk
    assert "fails its CRC" in refused(bytes(data), "png16")
    chunks = png_chunks(png16(84, 84))
    for ihdr, reason in ((struct.pack(">IIBBBBB", 84, 84, 8, 0, 0, 0, 0), "16-bit greyscale"),
                         (struct.pack(">IIBBBBB", 84, 84, 16, 2, 0, 0, 0), "16-bit greyscale"),
                         (struct.pack(">IIBBBBB", 84, 84, 16, 0, 0, 0, 1), "non-interlaced")):
        assert reason in refused(b"\x89PNG\r\n\x1a\n" + png_chunk(b"IHDR", ihdr) + b"".join(chunks[1:]), "png16")


def test_non_consecutive_idat_is_refused() -> None:
    chunks = split_idat(images.encode_image("png16", DEPTH, 90), 1000)
    layout = [chunks[0], chunks[1], png_chunk(b"tEXt", b"x"), *chunks[2:]]
    assert "consecutive" in refused(b"\x89PNG\r\n\x1a\n" + b"".join(layout), "png16")


# ---------------------------------------------------------------------------------------------------
# Fuzz: any damage to a valid frame gives the right image or DecodeError, never a larger one


@pytest.mark.slow
@settings(max_examples=1500, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True,
          database=None)
@given(st.sampled_from(["jpeg", "png16"]), st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)),
                                                     max_size=6),
       st.sampled_from(["flip", "insert", "truncate"]))
def test_damaged_frames_decode_to_the_declared_size_or_are_refused(codec: str, edits: list, how: str) -> None:
    data = bytearray(jpeg() if codec == "jpeg" else images.encode_image("png16", DEPTH, 90))
    head = min(len(data), 700)  # where the headers are
    for pos, value in edits:
        if how == "flip":
            data[pos % head] = value
        elif how == "insert":
            data[pos % head : pos % head] = bytes([0xFF, value])
        else:
            del data[max(2, pos % len(data)):]
    try:
        out = images.decode_image("x", codec, bytes(data))
    except p.DecodeError:
        return
    assert out.shape[:2] == images.image_size(codec, bytes(data)) and max(out.shape[:2]) <= images.MAX_IMAGE_SIDE


# ---------------------------------------------------------------------------------------------------
# OpenCV's own pixel limit and peak memory, in fresh processes

BIG_PNG = """
import sys, zlib, struct
def chunk(k, b): return struct.pack(">I", len(b)) + k + b + struct.pack(">I", zlib.crc32(b, zlib.crc32(k)))
side = 4200  # 17.6 Mpixel: over images.CV_MAX_PIXELS (16.8 M)
png = (b"\\x89PNG\\r\\n\\x1a\\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", side, side, 8, 0, 0, 0, 0))
       + chunk(b"IDAT", zlib.compress(b"\\0" * (side * (side + 1)), 1)) + chunk(b"IEND", b""))
{setup}
import numpy as np
try:
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
except cv2.error:
    img = None
print("DECODED" if img is not None else "REFUSED")
"""


@pytest.mark.slow
@pytest.mark.parametrize(("setup", "env_limit", "expected"), [
    ("import pvp4real.common.images\nimport cv2", None, "REFUSED"),  # the module sets the limit before cv2 loads
    ("import pvp4real.common\nimport cv2", None, "REFUSED"),  # so does the package every entry point loads first
    ("import cv2\nimport pvp4real.common.images", None, "DECODED"),  # too late: OpenCV read it when it loaded
    ("import pvp4real.common.images\nimport cv2", str(1 << 30), "DECODED"),  # the environment's own value wins
])
def test_opencv_pixel_limit_is_a_second_guard_set_before_cv2_loads(setup: str, env_limit: str | None,
                                                                    expected: str) -> None:
    env = {k: v for k, v in os.environ.items() if k != "OPENCV_IO_MAX_IMAGE_PIXELS"}
    if env_limit is not None:
        env["OPENCV_IO_MAX_IMAGE_PIXELS"] = env_limit
    proc = subprocess.run([sys.executable, "-c", BIG_PNG.replace("{setup}", setup)], capture_output=True,
                          text=True, env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().endswith(expected), proc.stdout + proc.stderr


PEAK = """
import json, sys
from pvp4real.common import images, protocol as p
import numpy as np

def kib(field):
    return next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith(field))

warm_rgb, warm_depth, data, codec = [open(f, "rb").read() for f in sys.argv[1:4]] + [sys.argv[4]]
images.decode_image("x", "jpeg", warm_rgb), images.decode_image("x", "png16", warm_depth)  # libraries loaded
with open("/proc/self/clear_refs", "w") as f:
    f.write("5")  # Linux: the peak (VmHWM) restarts from the resident size now
before = kib("VmRSS:")
try:
    result = list(images.decode_image("x", codec, data).shape)
except p.DecodeError as exc:
    result = str(exc)
print(json.dumps({"kib": kib("VmHWM:") - before, "result": result}))
"""


def _full_frames() -> dict[str, tuple[str, bytes, int]]:
    """name -> (codec, bytes, the decoded frame's bytes as declared by its header)."""
    rgb = RNG.integers(0, 256, (512, 512, 3), dtype=np.uint8)
    depth = RNG.uniform(0.2, 60.0, (512, 512)).astype(np.float32)
    progressive = jpeg(rgb, cv2.IMWRITE_JPEG_QUALITY, 100, cv2.IMWRITE_JPEG_PROGRESSIVE, 1)
    return {"512x512 JPEG q100": ("jpeg", jpeg(rgb, cv2.IMWRITE_JPEG_QUALITY, 100), 512 * 512 * 3),
            "512x512 progressive JPEG": ("jpeg", progressive, 512 * 512 * 3),
            "512x512 depth PNG": ("png16", images.encode_image("png16", depth, 90), 512 * 512 * 4),
            "TEM 16384x16384": ("jpeg", hostile.tem_jpeg(), 0),
            "PNG 60000x60000": ("png16", png16(60000, 60000, idat=b""), 0),
            "PNG inflate bomb": ("png16", hostile.png_inflate_bomb(), 0)}


SLACK_KIB = 512  # allocator and page granularity: a refused frame may still touch a few pages


@pytest.mark.slow
@pytest.mark.skipif(not os.access("/proc/self/clear_refs", os.W_OK), reason="needs Linux's resettable peak RSS")
def test_decode_peak_memory_is_within_4x_the_declared_frame(tmp_path: Path) -> None:
    """Peak resident memory of one decode, in a fresh process (OpenCV's allocations are invisible to
    tracemalloc): a frame within the limits takes at most 4x its decoded size, a refused one nothing."""
    warm_rgb, warm_depth = tmp_path / "warm.jpg", tmp_path / "warm.png"
    warm_rgb.write_bytes(jpeg())
    warm_depth.write_bytes(images.encode_image("png16", DEPTH, 90))
    peaks = {}
    for name, (codec, data, frame_bytes) in _full_frames().items():
        path = tmp_path / "frame"
        path.write_bytes(data)
        proc = subprocess.run([sys.executable, "-c", PEAK, str(warm_rgb), str(warm_depth), str(path), codec],
                              capture_output=True, text=True, timeout=120, check=True)
        peaks[name] = json.loads(proc.stdout)
        assert (frame_bytes > 0) == isinstance(peaks[name]["result"], list), (name, peaks[name])
        assert peaks[name]["kib"] * 1024 <= 4 * frame_bytes + SLACK_KIB * 1024, (name, peaks[name])
    print(json.dumps(peaks))
