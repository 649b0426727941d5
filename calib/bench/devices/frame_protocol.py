"""Binary frame format of the magnetometer-array serial link (protocol version 1).

The byte-by-byte specification, written for the firmware side, is ``docs/serial-protocol.md``;
this module is its reference implementation (encoder used by the firmware emulator, decoder
used by :class:`calib.bench.devices.array_link.ArrayLink`). All multi-byte fields are little-endian.

Layout of one measurement frame for ``N`` sensors (``M = ceil(N / 8)``)::

    offset      size  field
    0           2     sync word  0xA5 0x5A
    2           1     version/type  0x11 (high nibble: protocol version 1, low: type 1 = measurement)
    3           1     N, sensor count, 1..255
    4           2     seq, uint16 frame counter, +1 per sampling instant (wraps 65535 -> 0)
    6           4     mcu_time_us, uint32 sample time in MCU microseconds (wraps)
    10          1     range code: 0 = +/-2 G (12000 LSB/G), 1 = +/-8 G (3000 LSB/G)
    11          M     overflow bitmask, bit i (byte i // 8, bit i % 8, LSB first) = sensor i OVL
    11+M        2     temperature, int16 centi-degC (-32768 = not available)
    13+M        6N    readings, int16 x, y, z per sensor, sensors in array order
    13+M+6N     2     CRC-16/CCITT-FALSE over bytes 2 .. 12+M+6N (everything after the sync)

Frame length is ``15 + M + 6 N`` bytes (169 bytes for the 5x5 array).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

SYNC = b"\xa5\x5a"
PROTOCOL_VERSION = 1
TYPE_MEASUREMENT = 1
VERSION_TYPE = (PROTOCOL_VERSION << 4) | TYPE_MEASUREMENT  # 0x11
FIXED_HEADER_LEN = 11  # sync .. range byte: enough to know the frame length
MAX_SENSORS = 255
TEMPERATURE_NA = -32768  # int16 sentinel: board temperature not available
GAUSS_T = 1e-4

#: range code -> (full scale in tesla, tesla per LSB), QMC5883L datasheet values.
RANGES: dict[int, tuple[float, float]] = {
    0: (2.0 * GAUSS_T, GAUSS_T / 12000.0),  # +/-2 G, 12000 LSB/G
    1: (8.0 * GAUSS_T, GAUSS_T / 3000.0),  # +/-8 G, 3000 LSB/G
}

_HEAD = struct.Struct("<2sBBHIB")  # sync, version/type, N, seq, mcu_time_us, range
_CRC = struct.Struct("<H")
_TEMP = struct.Struct("<h")


class FrameError(ValueError):
    """A byte string that is not a valid frame; ``kind`` is "sync", "header", "length" or "crc"."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


def _make_crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _make_crc_table()


def crc16_ccitt_false(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final XOR.

    Check value: ``crc16_ccitt_false(b"123456789") == 0x29B1``. ``crc`` lets a caller
    continue a running CRC over several pieces.
    """
    table = _CRC_TABLE
    for byte in data:
        crc = ((crc << 8) & 0xFFFF) ^ table[(crc >> 8) ^ byte]
    return crc


def mask_len(n_sensors: int) -> int:
    """Bytes of overflow bitmask for ``n_sensors`` sensors: ceil(N / 8)."""
    return (n_sensors + 7) // 8


def frame_length(n_sensors: int) -> int:
    """Total frame length in bytes, sync word and CRC included: 15 + ceil(N/8) + 6 N."""
    return FIXED_HEADER_LEN + mask_len(n_sensors) + 2 + 6 * n_sensors + 2


def header_problem(buf: bytes | bytearray | memoryview, expected_n: int | None = None) -> str | None:
    """Sanity check of the fixed header at the start of ``buf`` (needs 11 bytes).

    Returns ``None`` when the header is plausible, else a short description. The sync word is
    assumed already matched. Checked: version/type byte, 1 <= N (and N == ``expected_n`` when
    given), range code known.
    """
    if buf[2] != VERSION_TYPE:
        return f"version/type byte 0x{buf[2]:02X}, expected 0x{VERSION_TYPE:02X}"
    n = buf[3]
    if n == 0:
        return "sensor count 0"
    if expected_n is not None and n != expected_n:
        return f"sensor count {n}, expected {expected_n}"
    if buf[10] not in RANGES:
        return f"range code {buf[10]} unknown"
    return None


@dataclass
class Frame:
    """One decoded measurement frame.

    ``counts`` are the raw int16 readings (N, 3) in sensor axes; ``B_T`` converts them to tesla
    with the frame's range. ``host_time`` is ``time.monotonic()`` when the frame was decoded
    (NaN for frames decoded outside a link).
    """

    seq: int
    mcu_time_us: int
    range_code: int
    counts: np.ndarray  # (N, 3) int16
    overflow: np.ndarray  # (N,) bool
    temperature_C: float  # NaN when the firmware sent "not available"
    host_time: float = math.nan

    @property
    def n_sensors(self) -> int:
        return int(self.counts.shape[0])

    @property
    def lsb_T(self) -> float:
        """Tesla per count for this frame's range."""
        return RANGES[self.range_code][1]

    @property
    def full_scale_T(self) -> float:
        """Full-scale field (+/-) for this frame's range, tesla."""
        return RANGES[self.range_code][0]

    @property
    def B_T(self) -> np.ndarray:
        """Readings in tesla, (N, 3) float64."""
        return self.counts.astype(np.float64) * self.lsb_T


def encode_frame(
    seq: int,
    mcu_time_us: int,
    range_code: int,
    counts: np.ndarray,
    overflow: np.ndarray | None = None,
    temperature_C: float = math.nan,
) -> bytes:
    """Encode one frame. ``seq`` and ``mcu_time_us`` are taken modulo 2^16 and 2^32.

    ``counts`` is (N, 3) integers within int16; ``overflow`` (N,) bool (default all clear);
    ``temperature_C`` is rounded to 0.01 degC and clipped to the int16 range; NaN is sent as
    "not available".
    """
    counts = np.asarray(counts)
    if counts.ndim != 2 or counts.shape[1] != 3 or not 1 <= counts.shape[0] <= MAX_SENSORS:
        raise ValueError(f"counts must be (N, 3) with 1 <= N <= {MAX_SENSORS}, got {counts.shape}")
    if counts.size and (counts.min() < -32768 or counts.max() > 32767):
        raise ValueError("counts outside the int16 range")
    if range_code not in RANGES:
        raise ValueError(f"unknown range code {range_code}")
    n = counts.shape[0]
    if overflow is None:
        overflow = np.zeros(n, dtype=bool)
    overflow = np.asarray(overflow, dtype=bool)
    if overflow.shape != (n,):
        raise ValueError(f"overflow must be ({n},), got {overflow.shape}")
    mask = np.packbits(overflow, bitorder="little").tobytes()
    if math.isnan(temperature_C):
        temp = TEMPERATURE_NA
    else:
        temp = int(min(32767, max(-32767, round(temperature_C * 100.0))))
    body = b"".join((
        _HEAD.pack(SYNC, VERSION_TYPE, n, seq & 0xFFFF, mcu_time_us & 0xFFFFFFFF, range_code),
        mask,
        _TEMP.pack(temp),
        counts.astype("<i2").tobytes(),
    ))
    return body + _CRC.pack(crc16_ccitt_false(memoryview(body)[2:]))


def decode_frame(
    buf: bytes | bytearray | memoryview,
    *,
    expected_n: int | None = None,
    host_time: float = math.nan,
) -> Frame:
    """Decode the frame at the start of ``buf`` (extra trailing bytes are ignored).

    Raises :class:`FrameError` with ``kind`` "sync", "header" (fixed header fails
    :func:`header_problem`), "length" (``buf`` shorter than the frame) or "crc".
    """
    buf = memoryview(buf)
    if len(buf) < FIXED_HEADER_LEN:
        raise FrameError("length", f"{len(buf)} bytes, a frame header needs {FIXED_HEADER_LEN}")
    if bytes(buf[:2]) != SYNC:
        raise FrameError("sync", f"sync word {bytes(buf[:2]).hex()}, expected {SYNC.hex()}")
    problem = header_problem(buf, expected_n)
    if problem is not None:
        raise FrameError("header", problem)
    n = buf[3]
    length = frame_length(n)
    if len(buf) < length:
        raise FrameError("length", f"{len(buf)} bytes, a frame of {n} sensors needs {length}")
    (crc,) = _CRC.unpack_from(buf, length - 2)
    calc = crc16_ccitt_false(buf[2:length - 2])
    if crc != calc:
        raise FrameError("crc", f"CRC 0x{crc:04X} received, 0x{calc:04X} computed")
    return unpack_frame(buf, n, host_time)


def unpack_frame(buf: bytes | memoryview, n: int, host_time: float = math.nan) -> Frame:
    """Fields of the frame at the start of ``buf`` for ``n`` sensors, header and CRC already
    checked (the reader's fast path; use :func:`decode_frame` otherwise)."""
    _, _, _, seq, t_us, range_code = _HEAD.unpack_from(buf, 0)
    m = mask_len(n)
    mask = np.frombuffer(buf, dtype=np.uint8, count=m, offset=FIXED_HEADER_LEN)
    overflow = np.unpackbits(mask, count=n, bitorder="little").astype(bool)
    (temp,) = _TEMP.unpack_from(buf, FIXED_HEADER_LEN + m)
    counts = np.frombuffer(buf, dtype="<i2", count=3 * n, offset=FIXED_HEADER_LEN + m + 2)
    return Frame(
        seq=seq,
        mcu_time_us=t_us,
        range_code=range_code,
        counts=counts.astype(np.int16).reshape(n, 3),
        overflow=overflow,
        temperature_C=math.nan if temp == TEMPERATURE_NA else temp / 100.0,
        host_time=host_time,
    )
