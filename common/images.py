"""A Step's compressed frames: JPEG (RGB) and 16-bit PNG (depth), their headers checked before OpenCV decodes.

Imported only by the Step encoder/decoder (lazily), so a process that decodes only Takeovers never loads
OpenCV. Untrusted bytes are parsed here in two guards:

1. The header, in Python, before any decoder sees it: every JPEG marker (standalone markers without a
   length: TEM, RST0-7, SOI, EOI; fill bytes; every SOFn; at most MAX_JPEG_SEGMENTS segments before the
   first scan and MAX_JPEG_SCANS scans in all) and every PNG chunk (IHDR first, CRCs checked, at most
   MAX_PNG_CHUNKS chunks, no compressed ancillary chunks, IDAT inflating to exactly the declared image).
   Only baseline, extended and progressive 8-bit JPEG with 1 or 3 components, and non-interlaced 16-bit
   greyscale PNG, at most MAX_IMAGE_SIDE pixels a side, reach OpenCV.
2. OpenCV's own pixel limit (`OPENCV_IO_MAX_IMAGE_PIXELS`, read once when cv2 loads): CV_MAX_PIXELS unless
   the environment sets it. It is process-wide, so it also covers the robot drivers' camera frames; it is
   a backstop (16.7 Mpixel), the per-side bound of 1. is the real one.

The decoded image must then have exactly the declared size, dtype and channels.
"""

from __future__ import annotations

import os
import re
import struct
import zlib

import numpy as np

from pvp4real.common.errors import DecodeError

DEPTH_SCALE_M = 0.001  # one PNG-16 unit of depth, in metres
# Depth is rounded to this before PNG encoding: 1 cm is still 4x finer than the observation's depth
# channel (255 levels over the camera's range), and it keeps the RGB-D Step under 12 KB.
DEPTH_QUANTUM_M = 0.01
MAX_IMAGE_SIDE = 512  # frames are resized on the robot; this bounds what a decoder allocates

CV_MAX_PIXELS = 1 << 24  # OpenCV's second guard: above any camera frame a driver decodes (4K is 8.3 Mpixel)
os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(CV_MAX_PIXELS))  # before cv2 loads: read only then

import cv2  # noqa: E402 - after its pixel limit is set

MAX_JPEG_SEGMENTS = 64  # markers before the first scan (OpenCV's JPEGs have 7)
MAX_JPEG_SCANS = 32  # SOS markers in all (a progressive colour JPEG from libjpeg has 10)
MAX_PNG_CHUNKS = 1024  # OpenCV writes one IDAT per 8 KB: 70 for the largest depth frame
JPEG_SOF_DECODED = {0xC0: "baseline", 0xC1: "extended sequential", 0xC2: "progressive"}
# SOFn that are frames too (their size is read) but not accepted: lossless, hierarchical, arithmetic-coded.
# 0xC4 (DHT), 0xC8 (JPG) and 0xCC (DAC) are in the range but are no frame headers.
JPEG_SOF_OTHER = {0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
JPEG_STANDALONE = {0x01, *range(0xD0, 0xD8)}  # TEM and RST0-7: markers without a length field
JPEG_SOI, JPEG_EOI, JPEG_SOS = 0xD8, 0xD9, 0xDA
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_COMPRESSED_ANCILLARY = {b"zTXt", b"iTXt", b"iCCP"}  # decompressed by libpng: no second inflate on the wire
_FILL = re.compile(rb"\xff+")


# ---------------------------------------------------------------------------------------------------
# Encoding


def encode_image(codec: str, img: np.ndarray, jpeg_quality: int) -> bytes:
    """`jpeg`: uint8 HxWx3 RGB; `png16`: float32 HxW metres, rounded to DEPTH_QUANTUM_M."""
    if codec == "jpeg":
        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(img[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    else:
        quantum = DEPTH_QUANTUM_M / DEPTH_SCALE_M
        depth = np.clip(np.nan_to_num(img, nan=0.0) / DEPTH_SCALE_M, 0, 65535)
        mm = (np.round(depth / quantum) * quantum).clip(0, 65535).astype(np.uint16)
        ok, buf = cv2.imencode(".png", mm, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise ValueError(f"OpenCV could not encode a {codec} image of shape {img.shape}")
    return buf.tobytes()


# ---------------------------------------------------------------------------------------------------
# Headers


def image_size(codec: str, data: bytes) -> tuple[int, int]:
    """(height, width) of a frame the decoder may decode, read from its header; DecodeError if it may not."""
    height, width = png_size(data) if codec == "png16" else jpeg_size(data)
    if not (0 < height <= MAX_IMAGE_SIDE and 0 < width <= MAX_IMAGE_SIDE):
        name = "depth" if codec == "png16" else "rgb"
        raise DecodeError(f"{name}: image of {width}x{height} exceeds {MAX_IMAGE_SIDE} per side")
    return height, width


def jpeg_size(data: bytes) -> tuple[int, int]:
    """Walks the markers up to the first scan; (height, width) of its one frame header."""
    if data[:2] != b"\xff\xd8":
        raise DecodeError("rgb: not a JPEG image")
    pos, frame = 2, None
    for _ in range(MAX_JPEG_SEGMENTS):
        marker, pos = _jpeg_marker(data, pos)
        if marker in JPEG_STANDALONE:
            continue
        if pos + 2 > len(data):
            raise DecodeError("rgb: JPEG truncated in a marker")
        length = int.from_bytes(data[pos : pos + 2], "big")
        if length < 2 or pos + length > len(data):
            raise DecodeError(f"rgb: JPEG segment 0x{marker:02X} of length {length} overruns the data")
        if marker in JPEG_SOF_DECODED or marker in JPEG_SOF_OTHER:
            if frame is not None:
                raise DecodeError("rgb: JPEG with two frame headers")
            frame = _jpeg_frame(marker, data[pos + 2 : pos + length])
        elif marker == JPEG_SOS:
            return _jpeg_first_scan(data, frame)
        pos += length
    raise DecodeError(f"rgb: JPEG with more than {MAX_JPEG_SEGMENTS} markers before its first scan")


def _jpeg_marker(data: bytes, pos: int) -> tuple[int, int]:
    """(marker code, position after it): a marker is 0xFF, any number of 0xFF fill bytes, then its code."""
    if pos >= len(data):
        raise DecodeError("rgb: JPEG truncated before its first scan")
    fill = _FILL.match(data, pos)
    if fill is None:
        raise DecodeError(f"rgb: corrupt JPEG marker stream at byte {pos}")
    if fill.end() >= len(data):
        raise DecodeError("rgb: JPEG truncated before its first scan")
    marker = data[fill.end()]
    if marker in (0x00, JPEG_SOI, JPEG_EOI):
        raise DecodeError(f"rgb: JPEG marker 0x{marker:02X} before the first scan")
    return marker, fill.end() + 1


def _jpeg_frame(marker: int, body: bytes) -> tuple[int, int]:
    if len(body) < 6:
        raise DecodeError("rgb: JPEG frame header too short")
    bits, height, width, components = struct.unpack(">BHHB", body[:6])
    if marker not in JPEG_SOF_DECODED:
        raise DecodeError(f"rgb: JPEG frame SOF{marker - 0xC0} ({width}x{height}) is not baseline, extended "
                          "or progressive")
    if bits != 8 or components not in (1, 3) or len(body) != 6 + 3 * components:
        raise DecodeError(f"rgb: JPEG must be 8-bit with 1 or 3 components, got {bits}-bit x{components}")
    for i in range(components):
        sampling = body[7 + 3 * i]
        if not (1 <= sampling >> 4 <= 4 and 1 <= sampling & 15 <= 4):
            raise DecodeError(f"rgb: JPEG component {i} has sampling factors 0x{sampling:02X}")
    return height, width


def _jpeg_first_scan(data: bytes, frame: tuple[int, int] | None) -> tuple[int, int]:
    if frame is None:
        raise DecodeError("rgb: JPEG scan before its frame header")
    # In entropy-coded data 0xFF is always followed by 0x00 or RSTn, so this counts every SOS (and any
    # that sits in a segment's payload: an over-count, on the safe side). Each scan is a decoder pass.
    scans = data.count(b"\xff\xda")
    if scans > MAX_JPEG_SCANS:
        raise DecodeError(f"rgb: JPEG with {scans} scans exceeds {MAX_JPEG_SCANS}")
    return frame


def png_size(data: bytes) -> tuple[int, int]:
    """Walks every chunk; (height, width) of a 16-bit greyscale PNG whose IDAT inflates to exactly that image."""
    if data[:8] != PNG_SIGNATURE:
        raise DecodeError("depth: not a PNG image")
    pos, size, idat, idat_done = 8, None, [], False
    for _ in range(MAX_PNG_CHUNKS):
        kind, body, pos = _png_chunk(data, pos)
        if (size is None) != (kind == b"IHDR"):
            raise DecodeError("depth: PNG must have exactly one IHDR, first")
        if kind == b"IHDR":
            size = _png_header(body)
        elif kind == b"IDAT":
            if idat_done:
                raise DecodeError("depth: PNG IDAT chunks must be consecutive")
            idat.append(body)
        elif kind == b"IEND":
            if pos != len(data):
                raise DecodeError("depth: PNG has data after IEND")
            _check_idat(idat, *size)
            return size
        else:
            _check_other_chunk(kind)
            idat_done = idat_done or bool(idat)
    raise DecodeError(f"depth: PNG with more than {MAX_PNG_CHUNKS} chunks")


def _png_chunk(data: bytes, pos: int) -> tuple[bytes, memoryview, int]:
    """(type, body, position of the next chunk) of the chunk at `pos`, its CRC checked."""
    if pos + 12 > len(data):
        raise DecodeError("depth: PNG truncated (no IEND chunk)")
    length, kind = struct.unpack(">I4s", data[pos : pos + 8])
    end = pos + 8 + length
    if length > 0x7FFFFFFF or end + 4 > len(data):
        raise DecodeError(f"depth: PNG chunk {kind!r} of {length} bytes overruns the data")
    body = memoryview(data)[pos + 8 : end]  # a view: the image data is never copied here
    if zlib.crc32(body, zlib.crc32(kind)) != int.from_bytes(data[end : end + 4], "big"):
        raise DecodeError(f"depth: PNG chunk {kind!r} fails its CRC")
    return kind, body, end + 4


def _png_header(body: memoryview) -> tuple[int, int]:
    if len(body) != 13:
        raise DecodeError("depth: PNG IHDR must be 13 bytes")
    width, height, bits, colour, compression, filtering, interlace = struct.unpack(">IIBBBBB", body)
    if bits != 16 or colour != 0:
        raise DecodeError(f"depth: PNG must be 16-bit greyscale, got {bits}-bit colour type {colour}")
    if compression != 0 or filtering != 0 or interlace != 0:
        raise DecodeError("depth: PNG must be non-interlaced with standard compression and filters")
    if not (0 < height <= MAX_IMAGE_SIDE and 0 < width <= MAX_IMAGE_SIDE):
        raise DecodeError(f"depth: image of {width}x{height} exceeds {MAX_IMAGE_SIDE} per side")
    return height, width


def _check_other_chunk(kind: bytes) -> None:
    if not kind.isalpha():
        raise DecodeError(f"depth: PNG chunk type {kind!r} is not four letters")
    if kind[0] < 0x61:  # upper-case first letter: critical (PLTE has no place in a greyscale image)
        raise DecodeError(f"depth: PNG critical chunk {kind!r} is not allowed")
    if kind in PNG_COMPRESSED_ANCILLARY:
        raise DecodeError(f"depth: PNG chunk {kind!r} (compressed) is not allowed")


def _check_idat(parts: list[memoryview], height: int, width: int) -> None:
    """The zlib stream must inflate to exactly the filtered image (a filter byte and 2 bytes a pixel per row):
    inflating at most one byte more than that bounds the work whatever the stream claims."""
    raw = height * (1 + 2 * width)
    inflater, got = zlib.decompressobj(), 0
    try:
        for part in parts:
            got += len(inflater.decompress(part, raw + 1 - got))
            if got > raw or inflater.unconsumed_tail:
                break
    except zlib.error as exc:
        raise DecodeError(f"depth: PNG image data is not a zlib stream ({exc})") from None
    if got != raw or not inflater.eof or inflater.unused_data or inflater.unconsumed_tail:
        raise DecodeError(f"depth: PNG image data does not inflate to exactly {raw} bytes for {width}x{height}")


# ---------------------------------------------------------------------------------------------------
# Decoding


def decode_image(name: str, codec: str, data: object) -> np.ndarray:
    """Compressed bytes → the frame (`jpeg`: uint8 HxWx3 RGB, `png16`: float32 HxW metres), or DecodeError."""
    if not isinstance(data, bytes):
        raise DecodeError(f"{name}: expected compressed image bytes")
    height, width = image_size(codec, data)
    flags = cv2.IMREAD_COLOR if codec == "jpeg" else cv2.IMREAD_UNCHANGED
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error:  # over OpenCV's pixel limit, or a decoder error it raises rather than returns
        img = None
    want = (np.uint8, 3) if codec == "jpeg" else (np.uint16, 2)
    if img is None or img.shape[:2] != (height, width) or (img.dtype, img.ndim) != want:
        got = "nothing" if img is None else f"{img.shape} {img.dtype}"
        raise DecodeError(f"{name}: corrupt {codec} image (declared {width}x{height}, decoded {got})")
    if codec == "jpeg":
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB, dst=img)  # in place: no second frame in memory
    return img.astype(np.float32) * np.float32(DEPTH_SCALE_M)
