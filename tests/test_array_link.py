"""Tests for the array serial link: frame protocol, ArrayLink reader, FirmwareEmulator.

The stream tests run the real reader against the real emulator through a real pty; the
byte-level resync tests feed hand-built streams through pyserial's ``loop://``.
"""

from __future__ import annotations

import binascii
import errno
import math
import time

import numpy as np
import pytest
import serial

from calib.bench.devices.array_link import ArrayLink, ArrayLinkError, Burst
from calib.bench.devices.firmware_emulator import FirmwareEmulator
from calib.bench.devices.frame_protocol import (
    RANGES,
    FrameError,
    crc16_ccitt_false,
    decode_frame,
    encode_frame,
    frame_length,
)

RATE = 100.0


class PlantStub:
    """Deterministic source: the readings are a function of the frame index k = t * RATE."""

    def __init__(self, n_sensors: int = 25, range_code: int = 1):
        self.n_sensors = n_sensors
        self.range_code = range_code

    def sample_counts(self, t_s: float):
        k = int(round(t_s * RATE))
        i = np.arange(self.n_sensors * 3).reshape(self.n_sensors, 3)
        counts = ((i * 7919 + k * 104729) % 65536 - 32768).astype(np.int16)
        counts[0] = (12000, -12000, 3000)  # known field: +/-1 G and 0.25 G at +/-2 G range
        overflow = (np.arange(self.n_sensors) * 3 + k) % 5 == 0
        return counts, overflow, 20.0 + (k % 1000) / 100.0

    def check(self, frame_seq: int, counts, overflow, temperature_C, mcu_time_us=None):
        """Assert that a decoded frame is exactly what this source produced for ``frame_seq``."""
        c, o, temp = self.sample_counts(frame_seq / RATE)
        np.testing.assert_array_equal(counts, c, err_msg=f"counts of seq {frame_seq}")
        np.testing.assert_array_equal(overflow, o, err_msg=f"overflow of seq {frame_seq}")
        assert temperature_C == pytest.approx(round(temp * 100) / 100, abs=1e-9)
        if mcu_time_us is not None:
            assert mcu_time_us == round(frame_seq / RATE * 1e6)


def _crc_bitwise(data: bytes) -> int:
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def _loop_link(data: bytes, **kwargs) -> ArrayLink:
    assert len(data) < 4096, "loop:// holds 4096 bytes; a bigger write would block"
    port = serial.serial_for_url("loop://", timeout=0.05)
    port.write(data)
    return ArrayLink(port, **kwargs)


def _frame(seq: int, n: int = 4, t_us: int | None = None, range_code: int = 0) -> bytes:
    counts = (np.arange(3 * n).reshape(n, 3) + 100 * seq) % 30000
    return encode_frame(seq, seq * 10_000 if t_us is None else t_us, range_code, counts,
                        np.arange(n) == seq % n, 21.5)


# ---------------------------------------------------------------------------------- protocol
def test_crc_check_value_and_table():
    assert crc16_ccitt_false(b"123456789") == 0x29B1
    assert crc16_ccitt_false(b"") == 0xFFFF
    rng = np.random.default_rng(3)
    for size in (1, 2, 17, 300):
        data = rng.bytes(size)
        assert crc16_ccitt_false(data) == _crc_bitwise(data) == binascii.crc_hqx(data, 0xFFFF)
    # running CRC over pieces
    assert crc16_ccitt_false(b"6789", crc16_ccitt_false(b"12345")) == 0x29B1


def test_golden_frame_layout():
    """The byte-exact example of docs/serial-protocol.md."""
    counts = np.array([[1, -1, 12000], [-3000, 0, 32767]])
    raw = encode_frame(0x1234, 0x89ABCDEF, 1, counts, np.array([False, True]), 23.45)
    assert raw.hex(" ") == ("a5 5a 11 02 34 12 ef cd ab 89 01 02 29 09 "
                            "01 00 ff ff e0 2e 48 f4 00 00 ff 7f dd c7")
    frame = decode_frame(raw)
    assert (frame.seq, frame.mcu_time_us, frame.range_code) == (0x1234, 0x89ABCDEF, 1)
    assert frame.temperature_C == pytest.approx(23.45)
    np.testing.assert_array_equal(frame.overflow, [False, True])
    np.testing.assert_allclose(frame.B_T[0], np.array([1, -1, 12000]) * 1e-4 / 3000, rtol=1e-15)


@pytest.mark.parametrize("n", [1, 5, 8, 9, 25, 100, 255])
def test_round_trip(n):
    rng = np.random.default_rng(n)
    counts = rng.integers(-32768, 32768, size=(n, 3)).astype(np.int16)
    overflow = rng.random(n) < 0.3
    raw = encode_frame(70000 + n, 2**32 + 5, n % 2, counts, overflow, -12.34)
    assert len(raw) == frame_length(n) == 15 + math.ceil(n / 8) + 6 * n
    frame = decode_frame(raw + b"trailing bytes are ignored", expected_n=n)
    assert frame.seq == (70000 + n) % 65536 and frame.mcu_time_us == 5
    assert frame.range_code == n % 2 and frame.n_sensors == n
    assert frame.counts.dtype == np.int16 and frame.counts.shape == (n, 3)
    np.testing.assert_array_equal(frame.counts, counts)
    np.testing.assert_array_equal(frame.overflow, overflow)
    assert frame.temperature_C == pytest.approx(-12.34)
    assert frame.lsb_T == RANGES[n % 2][1] and frame.full_scale_T == RANGES[n % 2][0]


@pytest.mark.parametrize("n, ovl, mask", [
    (9, [0, 8], b"\x01\x01"),
    (10, [9], b"\x00\x02"),
    (13, [1, 7, 12], b"\x82\x10"),
    (25, [24], b"\x00\x00\x00\x01"),
])
def test_overflow_bits(n, ovl, mask):
    overflow = np.zeros(n, dtype=bool)
    overflow[ovl] = True
    raw = encode_frame(0, 0, 0, np.zeros((n, 3), dtype=int), overflow)
    assert raw[11:11 + len(mask)] == mask  # bit i = byte i//8, bit i%8; padding bits zero
    np.testing.assert_array_equal(decode_frame(raw).overflow, overflow)


def test_temperature_not_available_and_conversion_constants():
    frame = decode_frame(encode_frame(0, 0, 0, np.zeros((1, 3), dtype=int)))
    assert math.isnan(frame.temperature_C)
    assert RANGES[0] == (pytest.approx(2e-4), pytest.approx(1e-4 / 12000))
    assert RANGES[1] == (pytest.approx(8e-4), pytest.approx(1e-4 / 3000))


def test_decode_rejects():
    raw = bytearray(_frame(7))
    with pytest.raises(FrameError) as exc:
        decode_frame(raw[:-1])
    assert exc.value.kind == "length"
    with pytest.raises(FrameError) as exc:
        decode_frame(raw, expected_n=5)
    assert exc.value.kind == "header"
    for pos, kind in ((0, "sync"), (2, "header"), (10, "header"), (20, "crc"), (len(raw) - 1, "crc")):
        bad = bytearray(raw)
        bad[pos] ^= 0x04
        with pytest.raises(FrameError) as exc:
            decode_frame(bad)
        assert exc.value.kind == kind, pos


# ---------------------------------------------------------------------------------- resync
def test_valid_frame_inside_broken_frame_is_found():
    good = [_frame(s) for s in (1, 2, 3, 4)]
    length = len(good[0])
    cut = 20  # keep the header and some payload of frame 2
    flipped = bytearray(good[3])
    flipped[30] ^= 0x10
    stream = (
        b"\x00\xa5"             # noise ending in half a sync word
        + good[0]
        + good[1][:cut]         # truncated frame: frame 3 starts inside its claimed span
        + good[2]
        + bytes(flipped)        # corrupted copy of frame 4 ...
        + good[3]               # ... immediately followed by the real one
        + good[3]               # duplicate
    )
    with _loop_link(stream, n_sensors=4) as link:
        frames = [link.read_frame(0.5) for _ in range(3)]
        assert link.read_frame(0.2, raise_on_timeout=False) is None
    assert [f.seq for f in frames] == [1, 3, 4]
    np.testing.assert_array_equal(frames[1].counts, decode_frame(good[2]).counts)
    s = link.stats
    assert s.crc_errors == 2 and s.header_errors == 0
    assert s.bytes_discarded == 2 + cut + length
    assert s.duplicates == 1 and s.frames_lost == 1 and s.frames_ok == 3


def test_header_sanity_rejects_without_waiting_for_a_frame():
    """A sync word followed by an impossible header costs one byte, not a frame length."""
    n4 = _frame(9)
    fakes = b"\xa5\x5a\x11\x07" + b"\xa5\x5a\x22\x04" + b"\xa5\x5a\x11\x04\0\0\0\0\0\0\x09"
    with _loop_link(fakes + n4, n_sensors=4) as link:
        assert link.read_frame(0.5).seq == 9
    assert link.stats.header_errors == 3 and link.stats.crc_errors == 0
    assert link.stats.bytes_discarded == len(fakes)


def test_sensor_count_locks_on_first_frame():
    stream = _frame(1, n=4) + _frame(2, n=6) + _frame(3, n=4)
    with _loop_link(stream) as link:
        assert link.n_sensors is None
        a, b = link.read_frame(0.5), link.read_frame(0.5)
    assert (a.seq, b.seq) == (1, 3) and link.n_sensors == 4
    assert link.stats.header_errors >= 1 and link.stats.frames_lost == 1


def test_seq_and_time_wrap_in_burst():
    t0 = 2**32 - 15_000
    seqs = [65534, 65535, 0, 2, 2, 3]  # wrap, one lost, one duplicate
    stream = b"".join(_frame(s, t_us=t0 + 10_000 * ((s - 65534) % 65536)) for s in seqs)
    with _loop_link(stream, n_sensors=4) as link:
        burst = link.read_burst(5, timeout_s=1.0)
    assert isinstance(burst, Burst) and len(burst) == 5
    np.testing.assert_array_equal(burst.seq, [65534, 65535, 0, 2, 3])
    assert burst.lost == 1 and link.stats.frames_lost == 1 and link.stats.duplicates == 1
    np.testing.assert_allclose(burst.mcu_time_s, t0 * 1e-6 + np.array([0, 0.01, 0.02, 0.04, 0.05]),
                               rtol=0, atol=1e-9)
    assert burst.B_T.shape == (5, 4, 3) and burst.overflow.shape == (5, 4)
    assert np.all(np.diff(burst.host_time) >= 0)


# ---------------------------------------------------------------------------------- pty stream
@pytest.mark.parametrize("range_code, lsb", [(0, 1e-4 / 12000), (1, 1e-4 / 3000)])
def test_clean_stream_through_pty(range_code, lsb):
    plant = PlantStub(range_code=range_code)
    emulator = FirmwareEmulator(plant, RATE, realtime=False, seed=1)
    with ArrayLink(emulator.port, n_sensors=25, timeout_s=2.0) as link, emulator:
        burst = link.read_burst(50, timeout_s=5.0)
    assert len(burst) == 50 and burst.lost == 0
    np.testing.assert_array_equal(burst.seq, np.arange(50))
    for k in range(50):
        plant.check(int(burst.seq[k]), burst.counts[k], burst.overflow[k], burst.temperature_C[k])
    np.testing.assert_allclose(burst.mcu_time_s, np.arange(50) / RATE, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(burst.B_T, burst.counts * lsb)
    expected = np.array([1e-4, -1e-4, 2.5e-5]) * (1 if range_code == 0 else 4)
    np.testing.assert_allclose(burst.B_T[:, 0], np.broadcast_to(expected, (50, 3)), rtol=1e-12)
    assert burst.counts.dtype == np.int16 and burst.B_T.dtype == np.float64
    assert link.stats.bytes_discarded == 0 and link.stats.crc_errors == 0


def test_corrupted_stream_through_pty():
    plant = PlantStub()
    n_frames = 300
    emulator = FirmwareEmulator(plant, RATE, realtime=False, seed=7, corrupt_prob=0.1, drop_prob=0.1,
                                duplicate_prob=0.1, garbage_prob=0.1, max_frames=n_frames)
    with ArrayLink(emulator.port, n_sensors=25) as link, emulator:
        burst = link.read_burst(100, timeout_s=5.0)
        rest = []
        while (frame := link.read_frame(0.3, raise_on_timeout=False)) is not None:
            rest.append(frame)
        assert emulator.join(2.0)
    inj, log, s = emulator.injected, emulator.log, link.stats
    assert min(inj["dropped"], inj["corrupted"], inj["duplicated"], inj["garbage_chunks"]) > 10

    # no corrupted frame accepted: every frame is exactly the source's
    seqs = list(burst.seq) + [f.seq for f in rest]
    for k in range(len(burst)):
        plant.check(int(burst.seq[k]), burst.counts[k], burst.overflow[k], burst.temperature_C[k])
    for f in rest:
        plant.check(f.seq, f.counts, f.overflow, f.temperature_C, f.mcu_time_us)
    # every frame that went out clean was found, once, in order
    bad = set(log["dropped"]) | set(log["corrupted"])
    assert seqs == [i for i in range(n_frames) if i not in bad]
    assert s.frames_ok == inj["sent"] == len(seqs)
    # lost counted = dropped + corrupted inside the reading window
    in_burst = [i for i in bad if burst.seq[0] < i < burst.seq[-1]]
    assert burst.lost == len(in_burst) > 0
    assert s.frames_lost == len([i for i in bad if seqs[0] < i < seqs[-1]])
    assert s.duplicates == inj["duplicated"]
    # every byte is accounted for: good frames, duplicates, and discarded junk
    length = frame_length(25)
    assert s.bytes_received == inj["bytes_sent"]
    assert s.bytes_discarded + link.buffered_bytes == inj["garbage_bytes"] + inj["corrupted"] * length
    assert s.bytes_discarded > 0 and s.crc_errors > 0


def test_vanished_port_keeps_partial_burst():
    plant = PlantStub()
    emulator = FirmwareEmulator(plant, 200.0, realtime=True, vanish_after_frames=30)
    link = ArrayLink(emulator.port, n_sensors=25)
    with emulator, link:
        with pytest.raises(ArrayLinkError) as exc:
            link.read_burst(1000, timeout_s=5.0)
        err = exc.value
        assert err.kind == "vanished" and emulator.injected["vanished"] == 1
        assert emulator.port in str(err) and "vanished" in str(err) and "\n" not in str(err)
        part = err.partial
        assert isinstance(part, Burst) and 10 <= len(part) <= 30
        np.testing.assert_array_equal(part.seq, np.arange(len(part)))
        for k in range(len(part)):
            c, o, _ = plant.sample_counts(part.seq[k] / 200.0)
            np.testing.assert_array_equal(part.counts[k], c)
        with pytest.raises(ArrayLinkError, match="vanished"):  # and it stays that way
            link.read_frame(0.1)


def test_emulator_stops_while_reader_is_stalled():
    emulator = FirmwareEmulator(PlantStub(), RATE, realtime=False)
    link = ArrayLink(emulator.port, n_sensors=25)
    emulator.start()
    time.sleep(0.3)  # the pty fills up and the writer blocks
    t = time.monotonic()
    emulator.stop()
    assert time.monotonic() - t < 1.0 and emulator.join(0)
    assert 0 < emulator.injected["bytes_sent"] < 10_000_000
    link.close()


# ---------------------------------------------------------------------------------- errors
def _uart_at_wrong_baud(data: bytes, tx_baud: int, rx_baud: int) -> bytes:
    """What a UART at ``rx_baud`` decodes from 8N1 bytes sent at ``tx_baud``."""
    bits = []
    for byte in data:
        bits += [0] + [(byte >> i) & 1 for i in range(8)] + [1]
    bits = np.array(bits + [1] * 20, dtype=np.uint8)
    step = tx_baud / rx_baud  # tx bit periods per rx bit period
    out = bytearray()
    pos = 0.0
    while True:
        lows = np.flatnonzero(bits[int(pos):] == 0)
        if not lows.size:
            return bytes(out)
        start = int(pos) + lows[0]
        def sample(k, start=start):
            return bits[min(len(bits) - 1, int(start + (k + 0.5) * step))]

        out.append(sum(int(sample(1 + i)) << i for i in range(8)))
        pos = start + 9.5 * step  # middle of the stop bit, then look for the next start bit


@pytest.mark.parametrize("kind", ["noise", "wrong_baud"])
def test_data_but_no_valid_frame(kind):
    if kind == "noise":
        data = np.random.default_rng(5).bytes(3000)
    else:
        stream = b"".join(_frame(s, n=25) for s in range(40))
        data = _uart_at_wrong_baud(stream, 921600, 115200)
        assert 500 < len(data) < 4096
    with _loop_link(data, n_sensors=25) as link:
        with pytest.raises(ArrayLinkError) as exc:
            link.read_frame(0.3)
    msg = str(exc.value)
    assert exc.value.kind == "timeout" and "loop://" in msg and "\n" not in msg
    assert f"received {len(data)} bytes" in msg and "no valid frame" in msg and "wrong baud" in msg


def test_no_data_at_all():
    with _loop_link(b"") as link:
        t = time.monotonic()
        with pytest.raises(ArrayLinkError) as exc:
            link.read_burst(3, timeout_s=0.2)
        assert time.monotonic() - t < 1.0
    assert "no data at all" in str(exc.value) and "0 of 3 frames" in str(exc.value)
    assert exc.value.kind == "timeout" and len(exc.value.partial) == 0


def test_missing_device():
    path = "/dev/ttyUSB_does_not_exist_42"
    with pytest.raises(ArrayLinkError) as exc:
        ArrayLink(path)
    assert exc.value.kind == "open" and path in str(exc.value) and "no such device" in str(exc.value)


def test_permission_denied(monkeypatch):
    def refuse(url, **kwargs):
        raise serial.SerialException(errno.EACCES, f"could not open port {url}: [Errno 13] Permission denied")

    monkeypatch.setattr(serial, "serial_for_url", refuse)
    with pytest.raises(ArrayLinkError) as exc:
        ArrayLink("/dev/ttyACM0")
    assert "/dev/ttyACM0" in str(exc.value) and "dialout" in str(exc.value)


def test_port_busy():
    emulator = FirmwareEmulator(PlantStub(), RATE)
    try:
        with ArrayLink(emulator.port):
            with pytest.raises(ArrayLinkError, match="busy"):
                ArrayLink(emulator.port)
    finally:
        emulator.stop()
