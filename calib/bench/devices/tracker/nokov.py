"""NOKOV XINGYING rigid bodies through the vendor's Python SDK (not on PyPI; docs/tracker.md)."""

from __future__ import annotations

import importlib
import time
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
from pirnet.pose import quat_canonical

#: Import name of NOKOV's Python SDK (ctypes wrapper ``nokovsdk.py`` in package ``nokov``,
#: distributed with XINGYING as a wheel, e.g. ``nokovpy-3.0.1-py3-none-any.whl``; not on PyPI).
NOKOV_SDK_MODULE = "nokov.nokovsdk"
#: NOKOV reports positions (and MeanError) in millimetres.
NOKOV_LENGTH_UNIT_M = 1e-3
#: Unit of ``FrameOfMocapData.iTimeStamp`` (an int64). ASSUMED microseconds (not documented in
#: the SDK wrapper); check on the bench: successive frames at 380 fps should differ by ~2632.
NOKOV_TIMESTAMP_UNIT_S = 1e-6
#: A lost body is streamed with a huge sentinel coordinate (observed in practice; not
#: documented): any |coordinate| at or above this many mm is treated as "not tracked".
NOKOV_LOST_COORD_MM = 1.0e6

_NOKOV_INSTALL = (
    "install the NOKOV Python SDK that ships with the XINGYING software (a wheel such as "
    "nokovpy-<version>-py3-none-any.whl in the XINGYING SDK folder: "
    "`python -m pip install <path-to-wheel>`), or put the folder containing its 'nokov' package "
    "on PYTHONPATH; see docs/tracker.md"
)


def _nokov_to_sample(raw: Any, *, body_id: str, host_time: float, frame: int | None = None,
                     timestamp: int | None = None,
                     timestamp_unit_s: float = NOKOV_TIMESTAMP_UNIT_S) -> RigidBodySample:
    """Normalise one NOKOV ``RigidBodyData`` (or any object with its attributes).

    Uses ``x, y, z`` (mm, tracker frame), ``qx, qy, qz, qw`` (scalar **last** in the SDK struct;
    reordered to scalar-first and normalised, ``w >= 0``) and ``MeanError`` (mm, optional; ->
    ``residual_m``). Invalid (``valid=False``, pose NaN) when a coordinate or quaternion
    component is not finite, a coordinate is the lost-body sentinel (``>= 1e6`` mm), or the
    quaternion is degenerate (norm < 0.5). ``timestamp`` (``iTimeStamp``) times
    ``timestamp_unit_s`` gives ``system_time``.
    """
    pos_mm = np.array([finite_float(getattr(raw, k, None)) for k in ("x", "y", "z")], dtype=object)
    quat = np.array([finite_float(getattr(raw, k, None)) for k in ("qw", "qx", "qy", "qz")], dtype=object)
    residual = finite_float(getattr(raw, "MeanError", None))
    residual_m = residual * NOKOV_LENGTH_UNIT_M if residual is not None and residual >= 0 else None
    system_time = None if timestamp is None else float(timestamp) * timestamp_unit_s
    ok = all(v is not None for v in pos_mm) and all(v is not None for v in quat)
    if ok:
        p = pos_mm.astype(float)
        q = quat.astype(float)
        qn = float(np.linalg.norm(q))
        ok = bool(np.all(np.abs(p) < NOKOV_LOST_COORD_MM)) and qn >= 0.5
    if not ok:
        return invalid_sample(body_id, host_time, system_time, frame, residual_m)
    return RigidBodySample(host_time, system_time, frame, body_id, p * NOKOV_LENGTH_UNIT_M,
                           quat_canonical(q / qn), True, residual_m)


class NokovTracker(StreamingTracker):
    """NOKOV XINGYING rigid bodies through the vendor SDK (:data:`NOKOV_SDK_MODULE`).

    The SDK is imported when the adapter is constructed; if it cannot be, TrackerError says how
    to install it. ``connect()`` creates ``PySDKClient``, calls ``Initialize(server_ip)``
    (0 = success), reads the rigid-body names with ``PyGetDataDescriptions`` and registers a
    data callback (``PySetDataCallback``) that normalises every rigid body of every new frame
    with :func:`_nokov_to_sample`. Body ids are the names defined in XINGYING.

    The SDK's client handle is a class attribute of ``PySDKClient``: use one NokovTracker per
    process. ``close()`` drops the client (its destructor uninitialises it).

    ``sdk`` injects a module object instead of importing (tests).
    """

    system = "NOKOV"

    def __init__(self, server_ip: str = "10.1.1.198", *, lost_after_s: float = DEFAULT_LOST_AFTER_S,
                 buffer_len: int = DEFAULT_BUFFER_LEN,
                 timestamp_unit_s: float = NOKOV_TIMESTAMP_UNIT_S, sdk: Any = None) -> None:
        super().__init__(lost_after_s, buffer_len)
        self.server_ip = str(server_ip)
        self.timestamp_unit_s = float(timestamp_unit_s)
        if sdk is None:
            try:
                sdk = importlib.import_module(NOKOV_SDK_MODULE)
            except (ImportError, OSError) as exc:  # OSError: the bundled .so/.dll failed to load
                raise TrackerError(
                    f"tracker: NOKOV SDK module {NOKOV_SDK_MODULE!r} cannot be imported "
                    f"({type(exc).__name__}: {exc}); {_NOKOV_INSTALL}") from exc
        self._sdk = sdk
        self._client = None
        self._names: dict[int, str] = {}
        self._last_frame: int | None = None

    def connect(self) -> None:
        if self._connected:
            return
        sdk = self._sdk
        client = sdk.PySDKClient()
        try:
            client.PySetVerbosityLevel(0)
        except Exception:  # noqa: BLE001 - verbosity is cosmetic
            pass
        ret = client.Initialize(self.server_ip.encode("utf-8"))
        if ret != 0:
            raise TrackerError(
                f"tracker: cannot connect to NOKOV XINGYING at {self.server_ip} (Initialize returned "
                f"{ret}); is SDK streaming enabled under 'Data Casting' and is this the network card "
                "address?")
        self._names = self._read_names(client)
        self._client = client
        self._connected = True
        client.PySetDataCallback(self._on_frame, None)

    def _read_names(self, client) -> dict[int, str]:
        sdk = self._sdk
        pdds = sdk.POINTER(sdk.DataDescriptions)()
        ret = client.PyGetDataDescriptions(pdds)
        if ret != 0 or not pdds:
            raise TrackerError(
                f"tracker: NOKOV at {self.server_ip}: cannot read the rigid-body definitions "
                f"(PyGetDataDescriptions returned {ret})")
        dds = pdds.contents
        rb_type = sdk.DataDescriptors.Descriptor_RigidBody.value
        names: dict[int, str] = {}
        for i in range(dds.nDataDescriptions):
            dd = dds.arrDataDescriptions[i]
            if dd.type != rb_type:
                continue
            rb = dd.Data.RigidBodyDescription.contents
            name = rb.szName
            names[int(rb.ID)] = name.decode("utf-8", errors="replace") if isinstance(name, bytes) else str(name)
        return names

    def _on_frame(self, p_frame, _user_data) -> None:
        try:
            if not p_frame:
                return
            frame = p_frame.contents
            fno = int(frame.iFrame)
            if fno == self._last_frame:  # the SDK can deliver a frame twice
                return
            self._last_frame = fno
            host = time.monotonic()
            ts = getattr(frame, "iTimeStamp", None)
            for i in range(frame.nRigidBodies):
                body = frame.RigidBodies[i]
                name = self._names.get(int(body.ID), f"id{int(body.ID)}")
                self._push(_nokov_to_sample(body, body_id=name, host_time=host, frame=fno,
                                            timestamp=ts, timestamp_unit_s=self.timestamp_unit_s))
        except Exception as exc:  # noqa: BLE001 - an exception must not vanish in a C callback
            self._fail(f"tracker: NOKOV frame callback failed: {type(exc).__name__}: {exc}")

    def _check_body(self, body_id: str) -> None:
        if body_id not in self._names.values():
            known = ", ".join(sorted(self._names.values())) or "none"
            raise TrackerError(f"tracker: body {body_id!r} is not defined in XINGYING (defined: {known})")

    def close(self) -> None:
        client, self._client = self._client, None
        if client is not None:
            try:
                # passing None would keep the current handler (the SDK reuses its global)
                client.PySetDataCallback(lambda *_: None, None)
            except Exception:  # noqa: BLE001
                pass
        del client  # PySDKClient.__del__ uninitialises and destroys the client
        self._connected = False
