"""A live dive's raw streams made into a recording: the sonar's Oculus log (``.oculus``) and the
MAVLink telemetry log (``.tlog``) that a live session writes beside its MCAP, read back as the
messages the live vehicle gave, and written as a tiltscan recording that ``tiltscan replay`` and
the console play (``tiltscan recording import``).

Both logs carry the topside's wall-clock arrival time of each message (the Oculus log's item
time, the tlog's 8-byte stamp), so they merge on one clock; the recording's time starts at the
first message. The conversions are the live link's own (:func:`core.io.mavlink_link.odometry_from_ned`,
:func:`core.io.mavlink_link.cam_tilt_to_deg`, :func:`core.io.oculus.ping_to_frame`): the same
bytes give the same messages as they did live (the stamps differ by the time it took to log them).
Only the vehicle's own messages (its system id) are read from the tlog; ours are skipped.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from core.config import Config
from core.io.mavlink_link import cam_tilt_to_deg, odometry_from_ned
from core.io.oculus import SIMPLE_PING_RESULT, OculusError, parse_ping, ping_to_frame
from core.io.oculus_log import read_oculus_log
from core.io.schemas import Compression
from core.types import Odometry, SonarFrame, TiltAngle

__all__ = ["import_raw_dive", "read_raw_dive"]

_PING_ID = SIMPLE_PING_RESULT.to_bytes(2, "little")


def _sonar(path: Path, config: Config) -> list[tuple[float, Any]]:
    """(arrival [s since the epoch], SonarFrame) of each ping; a damaged ping is an error naming it."""
    out = []
    for record in read_oculus_log(path):
        if record.payload[6:8] != _PING_ID:
            continue
        try:
            ping = parse_ping(record.payload)
        except OculusError as exc:
            raise OculusError(f"{path}: item at offset {record.offset}: {exc}") from None
        out.append((record.time_s, ping))
    return out


def _telemetry(path: Path, config: Config) -> list[tuple[float, Odometry | TiltAngle]]:
    """(arrival [s since the epoch], message) of the vehicle's odometry and tilt in a tlog."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    vehicle = config.live.vehicle_system_id
    tilt_range = (config.pantilt.mech_min_deg, config.pantilt.mech_max_deg)
    attitude: tuple[float, ...] | None = None
    out: list[tuple[float, Odometry | TiltAngle]] = []
    try:
        while (msg := log.recv_match(type=["ATTITUDE", "LOCAL_POSITION_NED", "NAMED_VALUE_FLOAT"])) is not None:
            if msg.get_srcSystem() != vehicle:
                continue
            t = float(msg._timestamp)
            kind = msg.get_type()
            if kind == "ATTITUDE":
                values = (msg.roll, msg.pitch, msg.yaw, msg.rollspeed, msg.pitchspeed, msg.yawspeed)
                if all(math.isfinite(v) for v in values):
                    attitude = tuple(float(v) for v in values)
            elif kind == "LOCAL_POSITION_NED" and attitude is not None:
                values = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
                if not all(math.isfinite(v) for v in values):
                    continue
                odometry = odometry_from_ned(
                    0.0,
                    position_ned_m=np.array([msg.x, msg.y, msg.z]),
                    velocity_ned_m_s=np.array([msg.vx, msg.vy, msg.vz]),
                    euler_frd_rad=(attitude[0], attitude[1], attitude[2]),
                    rates_frd_rad_s=np.array(attitude[3:]),
                )
                out.append((t, odometry))
            elif kind == "NAMED_VALUE_FLOAT" and str(msg.name).rstrip("\0") == "CamTilt":
                try:
                    deg = cam_tilt_to_deg(msg.value, range_deg=tilt_range)
                except ValueError:
                    continue
                out.append((t, TiltAngle(0.0, math.radians(deg))))
    finally:
        log.close()
    return out


def read_raw_dive(
    *, oculus_path: str | os.PathLike[str], tlog_path: str | os.PathLike[str] | None, config: Config
) -> list[SonarFrame | Odometry | TiltAngle]:
    """The dive's messages in time order, stamped from the first one [s]."""
    import dataclasses

    pings = _sonar(Path(oculus_path), config)
    telemetry = [] if tlog_path is None else _telemetry(Path(tlog_path), config)
    if not pings and not telemetry:
        raise ValueError(f"{oculus_path}: no ping (and no odometry in {tlog_path}) to import")
    t0 = min([t for t, _ in pings] + [t for t, _ in telemetry])
    merged: list[tuple[float, int, Any]] = [(t, 0, p) for t, p in pings] + [(t, 1, m) for t, m in telemetry]
    merged.sort(key=lambda item: (item[0], item[1]))
    out: list[SonarFrame | Odometry | TiltAngle] = []
    vfov = math.radians(config.sonar.vfov_deg)
    last = -math.inf
    for t, kind, item in merged:
        t_s = max(t - t0, math.nextafter(last, math.inf) if last > -math.inf else 0.0)
        last = t_s
        if kind == 0:
            out.append(ping_to_frame(item, t_s=t_s, vfov_rad=vfov))
        else:
            out.append(dataclasses.replace(item, t_s=t_s))
    return out


def import_raw_dive(
    *,
    oculus_path: str | os.PathLike[str],
    tlog_path: str | os.PathLike[str] | None,
    out_path: str | os.PathLike[str],
    config: Config,
    compression: Compression = "zstd",
) -> dict[str, Any]:
    """Write the dive as a tiltscan recording (the config first, then every message); return
    what was written."""
    from core.io.writer import Recorder

    messages = read_raw_dive(oculus_path=oculus_path, tlog_path=tlog_path, config=config)
    counts = {"sonar": 0, "odometry": 0, "tilt": 0}
    recorder = Recorder(out_path, compression=compression)
    try:
        recorder.write_config(config, t_s=0.0)
        for m in messages:
            recorder.write(m)
            counts["sonar" if isinstance(m, SonarFrame) else "odometry" if isinstance(m, Odometry) else "tilt"] += 1
    finally:
        recorder.close()
    return {"path": str(out_path), "messages": counts, "seconds": round(messages[-1].t_s, 3)}
