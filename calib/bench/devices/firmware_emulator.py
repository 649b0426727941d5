"""Emulator of the sensor-array firmware: serves frames of a simulated plant on a pty.

:class:`FirmwareEmulator` opens a pseudo-terminal pair, exposes the slave path as ``.port``
(open it with :class:`~calib.bench.devices.array_link.ArrayLink` like a real USB serial port), and
writes frames of ``docs/serial-protocol.md`` from a background thread.

The *source* is duck-typed (the simulated plant implements it)::

    source.n_sensors: int
    source.range_code: int                      # read for every frame
    source.sample_counts(t_s: float) -> (counts (N, 3) int16, overflow (N,) bool, temperature_C)

Time is simulated: frame ``k`` (counting from ``start_index``) has ``seq = k mod 2^16``,
sample time ``t_s = k / rate_hz`` and ``mcu_time_us = round(t_s * 1e6) mod 2^32``, so the data
never depend on wall-clock jitter. ``realtime=True`` paces the writes at ``rate_hz``;
``realtime=False`` writes as fast as the pty accepts. Writes block (in 50 ms slices, so
:meth:`stop` always returns) when the reader falls behind.

Fault injection, all drawn from one ``numpy`` Generator seeded by ``seed`` (deterministic byte
stream for a given configuration):

* per frame, at most one of ``drop_prob`` (not sent; ``seq`` still advances),
  ``corrupt_prob`` (1 to 3 random bits flipped anywhere in the frame, sync and CRC included),
  ``duplicate_prob`` (sent twice, back to back);
* before a frame, with ``garbage_prob``, a chunk of junk: random bytes, random bytes holding
  the sync word, a fake header that claims a full frame (so the next real frame starts inside
  the bogus one), or the truncated beginning of a real frame;
* ``vanish_after_frames``: after that many frame slots the master side is closed, as when the
  USB cable is pulled (data still in the pty is lost); :meth:`vanish` does it now.

``injected`` counts what was done and ``log`` lists the frame indices (``start_index``
based) that were dropped, corrupted or duplicated, for comparison with the reader's counters.
"""

from __future__ import annotations

import os
import select
import threading
import time
import tty
from typing import Any, Protocol

import numpy as np

from calib.bench.devices.frame_protocol import FIXED_HEADER_LEN, RANGES, SYNC, VERSION_TYPE, encode_frame

_FAULTS = ("corrupt_prob", "drop_prob", "duplicate_prob", "garbage_prob")
_WRITE_SLICE_S = 0.05


class FrameSource(Protocol):
    n_sensors: int
    range_code: int

    def sample_counts(self, t_s: float) -> tuple[np.ndarray, np.ndarray, float]: ...


class FirmwareEmulator:
    """Firmware stand-in writing frames of ``source`` to a pseudo-terminal (see module doc)."""

    def __init__(
        self,
        source: FrameSource,
        rate_hz: float = 100.0,
        *,
        realtime: bool = True,
        seed: int = 0,
        corrupt_prob: float = 0.0,
        drop_prob: float = 0.0,
        duplicate_prob: float = 0.0,
        garbage_prob: float = 0.0,
        vanish_after_frames: int | None = None,
        max_frames: int | None = None,
        start_index: int = 0,
    ):
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.source = source
        self.rate_hz = float(rate_hz)
        self.realtime = realtime
        self.max_frames = max_frames
        self.start_index = start_index
        self._lock = threading.Lock()
        self._faults = dict.fromkeys(_FAULTS, 0.0)
        self.set_faults(corrupt_prob=corrupt_prob, drop_prob=drop_prob,
                        duplicate_prob=duplicate_prob, garbage_prob=garbage_prob)
        self.vanish_after_frames = vanish_after_frames
        self._rng = np.random.default_rng(seed)
        self.injected: dict[str, int] = dict.fromkeys(
            ("frames", "sent", "dropped", "corrupted", "duplicated", "garbage_chunks",
             "garbage_bytes", "bytes_sent", "vanished"), 0)
        self.log: dict[str, list[int]] = {"dropped": [], "corrupted": [], "duplicated": []}
        self.error: BaseException | None = None  # what ended the writer thread, if not a stop
        self._stop = threading.Event()
        self._vanish_now = threading.Event()
        self._thread: threading.Thread | None = None
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.port: str = os.ttyname(self._slave)

    # ------------------------------------------------------------------ control
    def set_faults(self, **probs: float) -> None:
        """Change fault probabilities (``corrupt_prob``, ``drop_prob``, ``duplicate_prob``,
        ``garbage_prob``) while running; the first three together must not exceed 1."""
        unknown = set(probs) - set(_FAULTS)
        if unknown:
            raise TypeError(f"unknown fault(s): {sorted(unknown)}")
        with self._lock:
            new = {**self._faults, **{k: float(v) for k, v in probs.items()}}
            if any(not 0.0 <= p <= 1.0 for p in new.values()):
                raise ValueError(f"probabilities must be in [0, 1]: {new}")
            if new["corrupt_prob"] + new["drop_prob"] + new["duplicate_prob"] > 1.0:
                raise ValueError("corrupt_prob + drop_prob + duplicate_prob must be <= 1")
            self._faults = new

    def vanish(self) -> None:
        """Pull the cable: the writer closes the master side at its next frame slot."""
        self._vanish_now.set()

    def start(self) -> FirmwareEmulator:
        if self._thread is not None:
            raise RuntimeError("emulator already started")
        self._thread = threading.Thread(target=self._run, name=f"firmware-emulator {self.port}", daemon=True)
        self._thread.start()
        return self

    def join(self, timeout: float | None = None) -> bool:
        """Wait for the writer to finish on its own (``max_frames`` / vanish); True if it has."""
        if self._thread is None:
            return False
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def stop(self) -> None:
        """Stop writing and close the pty (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self._close_fds()

    def __enter__(self) -> FirmwareEmulator:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    # ------------------------------------------------------------------ frames
    def frame_at(self, index: int) -> bytes:
        """The clean frame of slot ``index`` (``start_index`` based numbering)."""
        t_s = index / self.rate_hz
        counts, overflow, temperature_C = self.source.sample_counts(t_s)
        return encode_frame(
            seq=index & 0xFFFF,
            mcu_time_us=int(round(t_s * 1e6)),
            range_code=int(self.source.range_code),
            counts=counts,
            overflow=overflow,
            temperature_C=float(temperature_C),
        )

    def _garbage(self, frame: bytes) -> bytes:
        rng = self._rng
        kind = int(rng.integers(4))
        if kind == 0:  # plain noise
            return rng.bytes(int(rng.integers(1, 49)))
        if kind == 1:  # noise holding the sync word
            noise = bytearray(rng.bytes(int(rng.integers(0, 40))))
            at = int(rng.integers(0, len(noise) + 1))
            noise[at:at] = SYNC
            return bytes(noise)
        if kind == 2:  # fake but plausible header: the reader must wait a whole frame length
            fake = bytearray(SYNC + bytes((VERSION_TYPE, self.source.n_sensors)))
            fake += rng.bytes(6)  # seq, time
            fake.append(int(rng.choice(list(RANGES))))
            return bytes(fake) + rng.bytes(int(rng.integers(0, 20)))
        # truncated start of a real frame (MCU reset in the middle of a transmission)
        return frame[: int(rng.integers(FIXED_HEADER_LEN, len(frame)))]

    def _corrupt(self, frame: bytes) -> bytes:
        rng = self._rng
        bad = bytearray(frame)
        n_bits = int(rng.integers(1, 4))
        for bit in rng.choice(8 * len(bad), size=n_bits, replace=False):
            bad[int(bit) // 8] ^= 1 << (int(bit) % 8)
        return bytes(bad)

    # ------------------------------------------------------------------ writer thread
    def _run(self) -> None:
        try:
            self._serve()
        except OSError as exc:  # e.g. EIO: nobody can read the slave any more
            self.error = exc

    def _serve(self) -> None:
        rng = self._rng
        inj = self.injected
        t0 = time.monotonic()
        k = 0
        while not self._stop.is_set():
            if self.max_frames is not None and k >= self.max_frames:
                return
            if self._vanish_now.is_set() or (
                self.vanish_after_frames is not None and k >= self.vanish_after_frames
            ):
                inj["vanished"] = 1
                self._close_fds()
                return
            if self.realtime:
                delay = t0 + k / self.rate_hz - time.monotonic()
                if delay > 0 and self._stop.wait(delay):
                    return
            index = self.start_index + k
            with self._lock:
                faults = dict(self._faults)
            frame = self.frame_at(index)
            out = []
            if rng.random() < faults["garbage_prob"]:
                junk = self._garbage(frame)
                inj["garbage_chunks"] += 1
                inj["garbage_bytes"] += len(junk)
                out.append(junk)
            u = rng.random()
            if u < faults["drop_prob"]:
                inj["dropped"] += 1
                self.log["dropped"].append(index)
            elif u < faults["drop_prob"] + faults["corrupt_prob"]:
                inj["corrupted"] += 1
                self.log["corrupted"].append(index)
                out.append(self._corrupt(frame))
            elif u < faults["drop_prob"] + faults["corrupt_prob"] + faults["duplicate_prob"]:
                inj["duplicated"] += 1
                self.log["duplicated"].append(index)
                out += [frame, frame]
                inj["sent"] += 1
            else:
                out.append(frame)
                inj["sent"] += 1
            inj["frames"] += 1
            k += 1
            if not self._write_all(b"".join(out)):
                return

    def _write_all(self, data: bytes) -> bool:
        """Write everything, waiting for room; False if stopped first."""
        view = memoryview(data)
        while view:
            if self._stop.is_set():
                return False
            try:
                n = os.write(self._master, view)
            except BlockingIOError:
                select.select([], [self._master], [], _WRITE_SLICE_S)
                continue
            view = view[n:]
            self.injected["bytes_sent"] += n
        return True

    def _close_fds(self) -> None:
        with self._lock:
            for name in ("_master", "_slave"):
                fd = getattr(self, name)
                if fd is not None:
                    setattr(self, name, None)
                    try:
                        os.close(fd)
                    except OSError:
                        pass
