"""Qualisys QTM 6DOF bodies through ``qtm-rt`` (asyncio, on a private thread; docs/tracker.md)."""

from __future__ import annotations

import asyncio
import concurrent.futures
import importlib
import threading
import time
import xml.etree.ElementTree as ET
from typing import Any

import numpy as np

from calib.bench.devices.tracker.base import (
    DEFAULT_LOST_AFTER_S,
    RigidBodySample,
    TrackerError,
    finite_float,
    invalid_sample,
)
from calib.bench.devices.tracker.stream import DEFAULT_BUFFER_LEN, StreamingTracker
from pirnet.pose import matrix_to_quat

#: Import name of Qualisys' RT client (``pip install qtm-rt``; tested against the 3.1.0 API).
QTM_RT_MODULE = "qtm_rt"
QTM_LENGTH_UNIT_M = 1e-3  # QTM streams positions and residuals in mm
#: QTM's packet timestamp (``QRTPacket.timestamp``) is in microseconds (RT protocol).
QTM_TIMESTAMP_UNIT_S = 1e-6
QTM_ORTHO_TOL = 1e-3  # a streamed rotation matrix further from orthonormal is "not tracked"


def _qtm_to_sample(position: Any, rotation: Any, residual: Any = None, *, body_id: str,
                   host_time: float, frame: int | None = None, timestamp: int | None = None,
                   timestamp_unit_s: float = QTM_TIMESTAMP_UNIT_S) -> RigidBodySample:
    """Normalise one body of a QTM ``6d``/``6dres`` packet component.

    ``position`` -- ``RT6DBodyPosition`` (x, y, z) in mm; ``rotation`` -- ``RT6DBodyRotation``
    (its ``.matrix``) or 9 numbers, the 3x3 rotation in **column-major** order
    (``R[i][j] = m[3 j + i]``, as Qualisys' own qfly reads it); ``residual`` --
    ``RT6DBodyResidual`` (``.residual``, mm) or a number or None. QTM sends NaN for a body it
    does not track: any non-finite position/matrix entry, or a matrix that is not a rotation,
    makes the sample invalid (pose NaN).
    """
    m = getattr(rotation, "matrix", rotation)
    res = getattr(residual, "residual", residual)
    res = finite_float(res) if res is not None else None
    residual_m = res * QTM_LENGTH_UNIT_M if res is not None and res >= 0 else None
    system_time = None if timestamp is None else float(timestamp) * timestamp_unit_s
    try:
        p = np.array([float(v) for v in position], dtype=float)
        M = np.array([float(v) for v in m], dtype=float)
    except (TypeError, ValueError):
        return invalid_sample(body_id, host_time, system_time, frame, residual_m)
    if p.shape != (3,) or M.shape != (9,) or not (np.all(np.isfinite(p)) and np.all(np.isfinite(M))):
        return invalid_sample(body_id, host_time, system_time, frame, residual_m)
    R = M.reshape(3, 3).T  # column-major -> R[i, j] = m[3 j + i]
    if np.max(np.abs(R.T @ R - np.eye(3))) > QTM_ORTHO_TOL or np.linalg.det(R) <= 0:
        return invalid_sample(body_id, host_time, system_time, frame, residual_m)
    return RigidBodySample(host_time, system_time, frame, body_id, p * QTM_LENGTH_UNIT_M,
                           matrix_to_quat(R), True, residual_m)


def _qtm_body_names(xml: str | bytes) -> list[str]:
    """Body names, in stream order, from ``get_parameters(["6d"])`` XML (``*/Body/Name``)."""
    if isinstance(xml, bytes):
        xml = xml.rstrip(b"\x00")
    root = ET.fromstring(xml)
    return [(e.text or "").strip() for e in root.findall("*/Body/Name")]


class QualisysTracker(StreamingTracker):
    """Qualisys QTM 6DOF bodies through ``qtm-rt`` (asyncio, run on a private thread).

    ``connect()`` starts an event loop thread and there: ``await qtm_rt.connect(host, port=,
    version=, on_disconnect=, timeout=)`` (None = failure), reads the body names with
    ``get_parameters(parameters=["6d"])`` (XML, ``*/Body/Name``, index = stream order), and
    ``stream_frames(components=[component], on_packet=...)``. Each packet's
    ``get_6d_residual()`` (component ``"6dres"``, default) or ``get_6d()`` (``"6d"``) gives, per
    body, position (mm) and column-major rotation matrix, normalised by :func:`_qtm_to_sample`.
    ``close()`` awaits ``stream_frames_stop()`` and calls ``disconnect()``.

    ``qtm_rt_module`` injects a module object instead of importing ``qtm_rt`` (tests).
    """

    system = "Qualisys"

    def __init__(self, host: str = "127.0.0.1", *, port: int = 22223, version: str = "1.25",
                 component: str = "6dres", lost_after_s: float = DEFAULT_LOST_AFTER_S,
                 buffer_len: int = DEFAULT_BUFFER_LEN, timeout_s: float = 5.0,
                 timestamp_unit_s: float = QTM_TIMESTAMP_UNIT_S, qtm_rt_module: Any = None) -> None:
        super().__init__(lost_after_s, buffer_len)
        if component not in ("6d", "6dres"):
            raise ValueError(f"QualisysTracker: component must be '6d' or '6dres', got {component!r}")
        if qtm_rt_module is None:
            try:
                qtm_rt_module = importlib.import_module(QTM_RT_MODULE)
            except ImportError as exc:
                raise TrackerError(
                    f"tracker: Qualisys client {QTM_RT_MODULE!r} is not installed ({exc}); "
                    "`python -m pip install qtm-rt`") from exc
        self._qtm = qtm_rt_module
        self.host, self.port, self.version = str(host), int(port), str(version)
        self.component = component
        self.timeout_s = float(timeout_s)
        self.timestamp_unit_s = float(timestamp_unit_s)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._conn = None
        self._names: list[str] = []
        self._closing = False

    # -- loop thread -------------------------------------------------------------------

    def _run_loop(self) -> None:
        asyncio.set_event_loop(self._loop)
        self._loop.run_forever()

    def _stop_loop(self) -> None:
        loop, thread = self._loop, self._thread
        self._loop = self._thread = None
        if loop is not None:
            loop.call_soon_threadsafe(loop.stop)
        if thread is not None:
            thread.join(timeout=self.timeout_s)
        if loop is not None and not (thread is not None and thread.is_alive()):
            loop.close()

    def _run(self, coro, timeout: float):
        fut = asyncio.run_coroutine_threadsafe(coro, self._loop)
        try:
            return fut.result(timeout=timeout)
        except concurrent.futures.TimeoutError:
            fut.cancel()
            raise TrackerError(
                f"tracker: QTM at {self.host}:{self.port} did not answer within {timeout:.1f} s") from None

    def connect(self) -> None:
        if self._connected:
            return
        self._closing = False
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._run_loop, name="qtm-rt", daemon=True)
        self._thread.start()
        try:
            self._run(self._start(), self.timeout_s + 1.0)
        except Exception as exc:  # noqa: BLE001 - qtm_rt raises its own exception types
            self._abort()
            if isinstance(exc, TrackerError):
                raise
            raise TrackerError(f"tracker: QTM at {self.host}:{self.port}: {type(exc).__name__}: {exc}") from exc
        self._connected = True

    def _abort(self) -> None:
        self._closing = True
        try:
            if self._conn is not None:
                self._run(self._stop(), self.timeout_s)
        except Exception:  # noqa: BLE001 - best effort on the way out
            pass
        self._stop_loop()

    async def _start(self) -> None:
        conn = await self._qtm.connect(self.host, port=self.port, version=self.version,
                                       on_disconnect=self._on_disconnect, timeout=self.timeout_s)
        if conn is None:
            raise TrackerError(
                f"tracker: cannot connect to QTM at {self.host}:{self.port} "
                "(is QTM running, with the real-time server enabled?)")
        self._conn = conn
        xml = await conn.get_parameters(parameters=["6d"])
        self._names = _qtm_body_names(xml)
        await conn.stream_frames(components=[self.component], on_packet=self._on_packet)

    async def _stop(self) -> None:
        conn, self._conn = self._conn, None
        if conn is None:
            return
        try:
            await conn.stream_frames_stop()
        finally:
            conn.disconnect()

    # -- callbacks (loop thread) -------------------------------------------------------

    def _on_disconnect(self, reason=None) -> None:
        if not self._closing:
            self._fail(f"tracker: QTM at {self.host}:{self.port} disconnected ({reason})")

    def _on_packet(self, packet) -> None:
        try:
            host = time.monotonic()
            got = packet.get_6d_residual() if self.component == "6dres" else packet.get_6d()
            if got is None:
                return
            _, bodies = got
            for i, body in enumerate(bodies):
                name = self._names[i] if i < len(self._names) and self._names[i] else f"body{i}"
                pos, rot = body[0], body[1]
                res = body[2] if len(body) > 2 else None
                self._push(_qtm_to_sample(pos, rot, res, body_id=name, host_time=host,
                                          frame=packet.framenumber, timestamp=packet.timestamp,
                                          timestamp_unit_s=self.timestamp_unit_s))
        except Exception as exc:  # noqa: BLE001 - do not let a parse error vanish in asyncio
            self._fail(f"tracker: QTM packet callback failed: {type(exc).__name__}: {exc}")

    def _check_body(self, body_id: str) -> None:
        if body_id not in self._names:
            raise TrackerError(
                f"tracker: body {body_id!r} is not defined in QTM's 6DOF settings "
                f"(defined: {', '.join(self._names) or 'none'})")

    def close(self) -> None:
        if self._loop is not None:
            self._abort()
        self._connected = False
