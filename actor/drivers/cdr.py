"""A small OMG CDR (XCDR1, little-endian) writer/reader for the few ROS 2 messages the robot needs.

ROS 2 puts every message on the wire as a 4-byte encapsulation header (`00 01 00 00`: CDR_LE) followed by
the fields in declaration order, each aligned to its own size (8 for doubles, 4 for uint32/int32)
counted from the end of the header. Strings are a uint32 length that counts a NUL terminator, the bytes and
the NUL; sequences are a uint32 element count then the elements. That is all geometry_msgs/Twist,
sensor_msgs/Image and sensor_msgs/CompressedImage use, so no IDL compiler or ROS install is needed.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

CDR_LE = b"\x00\x01\x00\x00"
CDR_BE = b"\x00\x00\x00\x00"
MAX_SEQUENCE = 64 * 1024 * 1024  # a bound on any length field we accept (a 4K RGB image is 25 MB)


class CdrError(ValueError):
    """The bytes are not a well-formed message of the expected type."""


class CdrWriter:
    """Appends aligned little-endian fields after the encapsulation header."""

    def __init__(self) -> None:
        self._body = bytearray()

    def _align(self, size: int) -> None:
        self._body.extend(b"\0" * (-len(self._body) % size))

    def _pack(self, fmt: str, *values: float | int) -> None:
        self._align(struct.calcsize(fmt[-1]))
        self._body.extend(struct.pack("<" + fmt, *values))

    def float64(self, *values: float) -> CdrWriter:
        self._pack(f"{len(values)}d", *values)
        return self

    def int32(self, value: int) -> CdrWriter:
        self._pack("i", value)
        return self

    def uint32(self, value: int) -> CdrWriter:
        self._pack("I", value)
        return self

    def uint8(self, value: int) -> CdrWriter:
        self._pack("B", value)
        return self

    def string(self, text: str) -> CdrWriter:
        raw = text.encode() + b"\0"
        self.uint32(len(raw))
        self._body.extend(raw)
        return self

    def octets(self, data: bytes | memoryview) -> CdrWriter:
        self.uint32(len(data))
        self._body.extend(data)
        return self

    def finish(self) -> bytes:
        return CDR_LE + bytes(self._body)


class CdrReader:
    """Reads aligned fields; every read checks bounds and raises CdrError past the end."""

    def __init__(self, data: bytes | memoryview) -> None:
        data = memoryview(data).cast("B")
        if len(data) < 4 or bytes(data[:2]) not in (CDR_LE[:2], CDR_BE[:2]):
            raise CdrError(f"not a CDR message: header {bytes(data[:4]).hex() or '(empty)'}")
        self._order = "<" if data[1] == 1 else ">"
        self._body = data[4:]
        self._pos = 0

    def _take(self, size: int, align: int) -> memoryview:
        self._pos += -self._pos % align
        end = self._pos + size
        if size < 0 or end > len(self._body):
            raise CdrError(f"truncated: need {size} bytes at offset {self._pos}, have {len(self._body) - self._pos}")
        chunk = self._body[self._pos:end]
        self._pos = end
        return chunk

    def _unpack(self, fmt: str, size: int) -> tuple:
        return struct.unpack(self._order + fmt, self._take(size * struct.calcsize(fmt[-1]), struct.calcsize(fmt[-1])))

    def float64(self, count: int = 1) -> tuple[float, ...]:
        return self._unpack(f"{count}d", count)

    def int32(self) -> int:
        return self._unpack("i", 1)[0]

    def uint32(self) -> int:
        return self._unpack("I", 1)[0]

    def uint8(self) -> int:
        return self._unpack("B", 1)[0]

    def _length(self) -> int:
        n = self.uint32()
        if n > MAX_SEQUENCE:
            raise CdrError(f"length field {n} exceeds the bound {MAX_SEQUENCE}")
        return n

    def string(self) -> str:
        n = self._length()
        raw = bytes(self._take(n, 1))
        if n == 0 or raw[-1] != 0:
            raise CdrError("string without its NUL terminator")
        try:
            return raw[:-1].decode()
        except UnicodeDecodeError as exc:
            raise CdrError(f"string is not UTF-8: {exc}") from None

    def octets(self) -> memoryview:
        return self._take(self._length(), 1)


# --- geometry_msgs/msg/Twist: Vector3 linear, Vector3 angular (six float64) -------------------------------


@dataclass(frozen=True)
class Twist:
    linear: tuple[float, float, float] = (0.0, 0.0, 0.0)
    angular: tuple[float, float, float] = (0.0, 0.0, 0.0)


def encode_twist(twist: Twist) -> bytes:
    return CdrWriter().float64(*twist.linear, *twist.angular).finish()


def decode_twist(data: bytes | memoryview) -> Twist:
    values = CdrReader(data).float64(6)
    return Twist(linear=values[:3], angular=values[3:])


# --- std_msgs/Header: builtin_interfaces/Time stamp (int32 sec, uint32 nanosec), string frame_id -----------


@dataclass(frozen=True)
class Header:
    sec: int = 0
    nanosec: int = 0
    frame_id: str = ""

    @property
    def stamp(self) -> float:
        return self.sec + self.nanosec * 1e-9


def _write_header(w: CdrWriter, header: Header) -> None:
    w.int32(header.sec).uint32(header.nanosec).string(header.frame_id)


def _read_header(r: CdrReader) -> Header:
    return Header(sec=r.int32(), nanosec=r.uint32(), frame_id=r.string())


# --- sensor_msgs/Image and sensor_msgs/CompressedImage --------------------------------------------------------


@dataclass(frozen=True)
class Image:
    """sensor_msgs/Image: raw pixels, `step` bytes a row, `encoding` e.g. rgb8, bgr8, mono8, 16UC1, 32FC1."""

    header: Header
    height: int
    width: int
    encoding: str
    is_bigendian: int
    step: int
    data: bytes | memoryview


@dataclass(frozen=True)
class CompressedImage:
    """sensor_msgs/CompressedImage: `format` e.g. "jpeg", "rgb8; jpeg compressed bgr8", "16UC1; compressedDepth png"."""

    header: Header
    format: str
    data: bytes | memoryview


def encode_image(img: Image) -> bytes:
    w = CdrWriter()
    _write_header(w, img.header)
    w.uint32(img.height).uint32(img.width).string(img.encoding).uint8(img.is_bigendian).uint32(img.step)
    return w.octets(img.data).finish()


def decode_image(data: bytes | memoryview) -> Image:
    r = CdrReader(data)
    header = _read_header(r)
    height, width, encoding = r.uint32(), r.uint32(), r.string()
    is_bigendian, step = r.uint8(), r.uint32()
    return Image(header, height, width, encoding, is_bigendian, step, r.octets())


def decode_compressed_image(data: bytes | memoryview) -> CompressedImage:
    r = CdrReader(data)
    header = _read_header(r)
    return CompressedImage(header, r.string(), r.octets())
