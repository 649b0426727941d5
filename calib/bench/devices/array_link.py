"""Host-side reader of the magnetometer-array serial stream.

:class:`ArrayLink` opens the port (any pyserial URL: a device path, a pty, ``loop://``),
finds frames in the byte stream (``docs/serial-protocol.md``), and returns them as
:class:`~calib.bench.devices.frame_protocol.Frame` or stacked in a :class:`Burst`.

Resynchronisation: the reader keeps a byte buffer. It scans for the sync word, checks the
fixed header (version/type, sensor count, range code), waits for the whole frame, checks the
CRC, and on any failure discards *one* byte and scans again, so a valid frame that begins
inside a broken one (a truncated frame, garbage that looks like a header) is still found.
Frames whose ``seq`` equals the previous good frame's are dropped as duplicates; a jump in
``seq`` adds ``(seq - previous - 1) mod 2^16`` to ``frames_lost``.

Every error is an :class:`ArrayLinkError` whose one-line message starts with the port.
"""

from __future__ import annotations

import errno
import time
from dataclasses import asdict, dataclass

import numpy as np
import serial

from calib.bench.devices.frame_protocol import (
    FIXED_HEADER_LEN,
    MAX_SENSORS,
    SYNC,
    Frame,
    crc16_ccitt_false,
    frame_length,
    header_problem,
    unpack_frame,
)

__all__ = ["ArrayLink", "ArrayLinkError", "Burst", "Frame", "LinkStats"]

_READ_CHUNK = 65536
_SYNC0 = SYNC[0]


class ArrayLinkError(Exception):
    """The link cannot deliver frames. The message is one line and names the port.

    ``kind`` is "open", "vanished", "timeout" or "closed". ``partial`` is set by
    :meth:`ArrayLink.read_burst` to the :class:`Burst` of frames read before the failure.
    """

    def __init__(self, message: str, *, port: str = "", kind: str = "", partial: Burst | None = None):
        super().__init__(message)
        self.port = port
        self.kind = kind
        self.partial = partial


@dataclass
class LinkStats:
    """Counters since the link was opened.

    ``bytes_discarded`` counts bytes that were not part of a frame that passed its CRC (noise,
    broken frames, bytes before the first frame); bytes of duplicate frames are not counted
    there. ``header_errors`` / ``crc_errors`` count candidate frames (a sync word) rejected by
    the header check / the CRC. ``frames_lost`` counts frames missing from the ``seq`` counter
    between good frames.
    """

    frames_ok: int = 0
    bytes_received: int = 0
    bytes_discarded: int = 0
    crc_errors: int = 0
    header_errors: int = 0
    duplicates: int = 0
    frames_lost: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


@dataclass
class Burst:
    """``n`` consecutive good frames, stacked.

    ``mcu_time_s`` is the MCU sample clock unwrapped (uint32 microseconds wrap every ~71.6 min)
    and converted to seconds, starting at the first frame's raw value. ``lost`` is the number
    of frames missing from ``seq`` inside the burst (the gap before its first frame is not
    counted here, only in :attr:`ArrayLink.stats`).
    """

    B_T: np.ndarray  # (n, N, 3) float64
    counts: np.ndarray  # (n, N, 3) int16
    overflow: np.ndarray  # (n, N) bool
    seq: np.ndarray  # (n,) int64, raw 16-bit counter
    mcu_time_s: np.ndarray  # (n,) float64, unwrapped
    host_time: np.ndarray  # (n,) float64, time.monotonic at decode
    temperature_C: np.ndarray  # (n,) float64
    range_code: np.ndarray  # (n,) uint8
    lost: int

    def __len__(self) -> int:
        return int(self.seq.shape[0])

    @classmethod
    def from_frames(cls, frames: list[Frame], n_sensors: int = 0) -> Burst:
        if frames:
            n_sensors = frames[0].n_sensors
        k = len(frames)
        counts = np.array([f.counts for f in frames], dtype=np.int16).reshape(k, n_sensors, 3)
        lsb = np.array([f.lsb_T for f in frames], dtype=np.float64)
        seq = np.array([f.seq for f in frames], dtype=np.int64)
        t_us = np.array([f.mcu_time_us for f in frames], dtype=np.int64)
        if k:
            steps = np.diff(t_us) % (1 << 32)
            mcu_time_s = (t_us[0] + np.concatenate(([0], np.cumsum(steps)))) * 1e-6
        else:
            mcu_time_s = np.zeros(0)
        lost = int(np.sum((np.diff(seq) - 1) % (1 << 16))) if k > 1 else 0
        return cls(
            B_T=counts.astype(np.float64) * lsb[:, None, None],
            counts=counts,
            overflow=np.array([f.overflow for f in frames], dtype=bool).reshape(k, n_sensors),
            seq=seq,
            mcu_time_s=mcu_time_s,
            host_time=np.array([f.host_time for f in frames], dtype=np.float64),
            temperature_C=np.array([f.temperature_C for f in frames], dtype=np.float64),
            range_code=np.array([f.range_code for f in frames], dtype=np.uint8),
            lost=lost,
        )


def _open_error(port: str, baudrate: int, exc: Exception) -> ArrayLinkError:
    code = getattr(exc, "errno", None)
    if code is None and exc.args and isinstance(exc.args[0], int):
        code = exc.args[0]
    if code == errno.ENOENT:
        why = "no such device (is the array plugged in and powered? see `ls /dev/ttyUSB* /dev/ttyACM*`)"
    elif code == errno.EACCES:
        why = "permission denied (add the user to the 'dialout' group, then log in again)"
    elif code in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EBUSY):
        why = "port is busy: another program has it open"
    elif isinstance(exc, ValueError):
        why = f"invalid settings (baud rate {baudrate}): {exc}"
    else:
        why = str(exc).replace("\n", " ")
    return ArrayLinkError(f"{port}: cannot open serial port: {why}", port=port, kind="open")


class ArrayLink:
    """Reader of frames from the sensor-array MCU.

    ``port`` is a pyserial URL / device path (opened with ``serial.serial_for_url``, locked
    exclusively where the platform supports it) or an already open ``serial.Serial``; either
    way the link owns the port, changes its ``timeout`` while reading and closes it in
    :meth:`close`. ``n_sensors`` pins the expected sensor count; when ``None`` it is taken from
    the first frame that passes its CRC, and frames with another count are rejected after that.
    ``timeout_s`` is the default wait for one frame.
    """

    def __init__(
        self,
        port: str | serial.SerialBase,
        baudrate: int = 921600,
        n_sensors: int | None = None,
        timeout_s: float = 1.0,
    ):
        if n_sensors is not None and not 1 <= n_sensors <= MAX_SENSORS:
            raise ValueError(f"n_sensors must be in 1..{MAX_SENSORS}, got {n_sensors}")
        if isinstance(port, str):
            self.port_name = port
            try:
                self._ser = serial.serial_for_url(port, baudrate=baudrate, timeout=timeout_s, exclusive=True)
            except (serial.SerialException, OSError, ValueError) as exc:
                raise _open_error(port, baudrate, exc) from None
        else:
            self._ser = port
            self.port_name = str(getattr(port, "port", None) or getattr(port, "name", None) or port)
        self.baudrate = baudrate
        self.n_sensors = n_sensors
        self.timeout_s = timeout_s
        self.stats = LinkStats()
        self._buf = bytearray()
        self._last_seq: int | None = None
        self._dead: tuple[str, str] | None = None  # (message, kind) once vanished or closed

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        if self._dead is None:
            self._dead = (f"{self.port_name}: link is closed", "closed")
        try:
            self._ser.close()
        except Exception:  # closing a vanished port may fail again; nothing left to do
            pass

    def __enter__(self) -> ArrayLink:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def buffered_bytes(self) -> int:
        """Bytes received but not yet consumed (an incomplete frame, a possible sync byte)."""
        return len(self._buf)

    def flush_input(self) -> int:
        """Drop everything received but not yet read (after a move: old frames); returns the
        bytes dropped. The sequence check restarts, so the gap is not counted as lost."""
        if self._dead is not None:
            raise ArrayLinkError(self._dead[0], port=self.port_name, kind=self._dead[1])
        try:
            pending = self._ser.in_waiting
            self._ser.reset_input_buffer()
        except (serial.SerialException, OSError) as exc:
            message = f"{self.port_name}: serial port vanished while flushing ({exc}); cable unplugged?"
            self._dead = (message, "vanished")
            raise ArrayLinkError(message, port=self.port_name, kind="vanished") from None
        dropped = len(self._buf) + pending
        self._buf.clear()
        self._last_seq = None
        return dropped

    # ------------------------------------------------------------------ reading
    def read_frame(self, timeout_s: float | None = None, *, raise_on_timeout: bool = True) -> Frame | None:
        """Next good, non-duplicate frame, waiting at most ``timeout_s`` (default the link's).

        On timeout raises :class:`ArrayLinkError` (``kind="timeout"``) saying whether no byte
        arrived at all or bytes arrived but none formed a valid frame; with
        ``raise_on_timeout=False`` returns ``None`` instead. A port that fails while reading
        raises ``kind="vanished"``.
        """
        wait = self.timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + wait
        before = LinkStats(**self.stats.as_dict())
        polled = False
        while True:
            frame = self._next_in_buffer()
            if frame is not None:
                return frame
            remaining = deadline - time.monotonic()
            if remaining <= 0 and polled:
                if not raise_on_timeout:
                    return None
                raise self._timeout_error(wait, before)
            self._fill(remaining)  # at least one read per call, so timeout_s=0 polls
            polled = True

    def read_burst(self, n: int, timeout_s: float | None = None) -> Burst:
        """``n`` good frames in a row, stacked into a :class:`Burst`.

        ``timeout_s`` bounds the whole burst; when ``None`` each frame may take up to the
        link's ``timeout_s``. On any failure the :class:`ArrayLinkError` carries the frames
        read so far as ``.partial``.
        """
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        frames: list[Frame] = []
        try:
            while len(frames) < n:
                wait = self.timeout_s if deadline is None else max(0.0, deadline - time.monotonic())
                frames.append(self.read_frame(wait))
        except ArrayLinkError as exc:
            partial = Burst.from_frames(frames, self.n_sensors or 0)
            detail = str(exc).removeprefix(f"{self.port_name}: ")
            raise ArrayLinkError(
                f"{self.port_name}: burst stopped after {len(frames)} of {n} frames: {detail}",
                port=self.port_name, kind=exc.kind, partial=partial,
            ) from None
        return Burst.from_frames(frames)

    # ------------------------------------------------------------------ internals
    def _fill(self, remaining: float) -> None:
        """Read whatever is available, waiting up to ``remaining`` seconds for the first byte."""
        if self._dead is not None:
            raise ArrayLinkError(self._dead[0], port=self.port_name, kind=self._dead[1])
        ser = self._ser
        try:
            ser.timeout = max(remaining, 1e-3)
            waiting = ser.in_waiting
            data = ser.read(min(max(waiting, 1), _READ_CHUNK))
        except (serial.SerialException, OSError) as exc:
            detail = str(exc).replace("\n", " ")
            message = (
                f"{self.port_name}: serial port vanished while reading ({detail}); "
                f"cable unplugged or MCU reset? {self.stats.frames_ok} frames were read before"
            )
            self._dead = (message, "vanished")
            raise ArrayLinkError(message, port=self.port_name, kind="vanished") from None
        if data:
            self.stats.bytes_received += len(data)
            self._buf += data

    def _discard(self, k: int) -> None:
        del self._buf[:k]
        self.stats.bytes_discarded += k

    def _next_in_buffer(self) -> Frame | None:
        """Consume the buffer up to the next good non-duplicate frame; None if it runs out."""
        buf = self._buf
        stats = self.stats
        while True:
            i = buf.find(SYNC)
            if i < 0:
                # keep a trailing first sync byte: its partner may be in the next read
                keep = 1 if buf and buf[-1] == _SYNC0 else 0
                if len(buf) - keep:
                    self._discard(len(buf) - keep)
                return None
            if i:
                self._discard(i)
            if len(buf) < FIXED_HEADER_LEN:
                return None
            if header_problem(buf, self.n_sensors) is not None:
                stats.header_errors += 1
                self._discard(1)
                continue
            length = frame_length(buf[3])
            if len(buf) < length:
                return None
            raw = bytes(buf[:length])
            if crc16_ccitt_false(raw[2:-2]) != int.from_bytes(raw[-2:], "little"):
                stats.crc_errors += 1
                self._discard(1)
                continue
            del buf[:length]
            frame = unpack_frame(raw, raw[3], time.monotonic())
            if self.n_sensors is None:
                self.n_sensors = frame.n_sensors
            if self._last_seq is not None:
                gap = (frame.seq - self._last_seq - 1) & 0xFFFF
                if gap == 0xFFFF:  # same seq as the previous good frame
                    stats.duplicates += 1
                    continue
                stats.frames_lost += gap
            self._last_seq = frame.seq
            stats.frames_ok += 1
            return frame

    def _timeout_error(self, wait: float, before: LinkStats) -> ArrayLinkError:
        now = self.stats
        seen = now.bytes_received - before.bytes_received
        head = f"{self.port_name}: no valid frame within {wait:.3g} s"
        if seen == 0:
            why = "no data at all (firmware not streaming, wrong port, or cable?)"
        else:
            dup = now.duplicates - before.duplicates
            why = (
                f"received {seen} bytes, discarded {now.bytes_discarded - before.bytes_discarded} "
                f"({now.crc_errors - before.crc_errors} CRC errors, "
                f"{now.header_errors - before.header_errors} bad headers"
                + (f", {dup} duplicate frames" if dup else "")
                + f"): data but no valid frame: wrong baud rate (using {self.baudrate})"
                + (f" or sensor count (expecting {self.n_sensors})" if self.n_sensors else "")
                + "?"
            )
        return ArrayLinkError(f"{head}: {why}", port=self.port_name, kind="timeout")
