"""The CAN FD frames between the controller (the policy's side) and the robot (an LBR iiwa
under a compliance controller, or the simulated robot), little-endian, 11-bit identifiers.

- 0x100 SETPOINT, controller -> robot, 15 bytes (16 on the bus): u8 version, u16 seq, 3 x f32
  Cartesian TCP setpoint (m, robot frame);
- 0x101 RESET, controller -> robot, 7 bytes: u8 version, u16 seq, u32 magic 0x52534554 ("RSET");
- 0x110 HEARTBEAT, controller -> robot, 5 bytes: u8 version, u32 counter (echoed on 0x210);
- 0x200 STATE, robot -> controller, 33 bytes (48 on the bus): u8 version, u16 seq (the last
  setpoint applied or RESET taken), u32 tick, 3 x f32 TCP (m), 3 x f32 contact force (N), u8
  status, u8 safety;
- 0x201 REFUSED, robot -> controller, 4 bytes: u8 version, u16 seq (the setpoint), u8 reason;
- 0x210 HEARTBEAT, robot -> controller, 5 bytes: u8 version, u32 counter.

`status`: 0 following setpoints, 1 holding (watchdog: setpoints stopped), 2 stopped (safety).
`safety`: 0 ok, 1 force above the threshold (latched until RESET).
`reason`: 1 outside the workspace, 2 step too large, 3 stopped (RESET first).
CAN FD carries 0-8, 12, 16, 20, 24, 32, 48 or 64 bytes: a frame is sent padded with zeros to the
next of those lengths (a SocketCAN driver would pad it anyway), and read at its own length or
padded, whatever the padding bytes (CAN FD does not fix them: stacks pad with 0x00, 0xCC or
0x55). A frame with an unknown id, a wrong length, a wrong version or a non-finite number raises
FrameError.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import can

VERSION = 1
RESET_MAGIC = 0x52534554

SETPOINT_ID, RESET_ID, CONTROLLER_HEARTBEAT_ID = 0x100, 0x101, 0x110
STATE_ID, REFUSED_ID, ROBOT_HEARTBEAT_ID = 0x200, 0x201, 0x210

FOLLOWING, HOLDING, STOPPED = 0, 1, 2  # status
SAFETY_OK, SAFETY_FORCE = 0, 1  # safety
OUTSIDE_WORKSPACE, STEP_TOO_LARGE, STOPPED_REFUSAL = 1, 2, 3  # refusal reasons


class FrameError(ValueError):
    """A CAN frame that is not one of the documented frames: says what is wrong."""


@dataclass(frozen=True)
class Setpoint:
    seq: int
    position: tuple[float, float, float]


@dataclass(frozen=True)
class Reset:
    seq: int


@dataclass(frozen=True)
class Heartbeat:
    counter: int
    from_robot: bool


@dataclass(frozen=True)
class State:
    seq: int
    tick: int
    tcp: tuple[float, float, float]
    force: tuple[float, float, float]
    status: int
    safety: int


@dataclass(frozen=True)
class Refused:
    seq: int
    reason: int


_FORMATS = {
    SETPOINT_ID: struct.Struct("<BH3f"),
    RESET_ID: struct.Struct("<BHI"),
    CONTROLLER_HEARTBEAT_ID: struct.Struct("<BI"),
    STATE_ID: struct.Struct("<BHI3f3fBB"),
    REFUSED_ID: struct.Struct("<BHB"),
    ROBOT_HEARTBEAT_ID: struct.Struct("<BI"),
}


def _on_the_bus(size: int) -> int:
    """The CAN FD data length that holds `size` bytes (0-8, 12, 16, 20, 24, 32, 48, 64)."""
    return can.util.dlc2len(can.util.len2dlc(size))


def _message(arbitration_id: int, *values) -> can.Message:
    data = _FORMATS[arbitration_id].pack(VERSION, *values)
    data += bytes(_on_the_bus(len(data)) - len(data))
    return can.Message(arbitration_id=arbitration_id, data=data, is_fd=True, is_extended_id=False)


def encode(frame) -> can.Message:
    if isinstance(frame, Setpoint):
        return _message(SETPOINT_ID, frame.seq & 0xFFFF, *frame.position)
    if isinstance(frame, Reset):
        return _message(RESET_ID, frame.seq & 0xFFFF, RESET_MAGIC)
    if isinstance(frame, Heartbeat):
        ident = ROBOT_HEARTBEAT_ID if frame.from_robot else CONTROLLER_HEARTBEAT_ID
        return _message(ident, frame.counter & 0xFFFFFFFF)
    if isinstance(frame, State):
        return _message(
            STATE_ID,
            frame.seq & 0xFFFF,
            frame.tick & 0xFFFFFFFF,
            *frame.tcp,
            *frame.force,
            frame.status,
            frame.safety,
        )
    if isinstance(frame, Refused):
        return _message(REFUSED_ID, frame.seq & 0xFFFF, frame.reason)
    raise TypeError(f"not a frame: {frame!r}")


def decode(msg: can.Message):
    """The frame a CAN message carries; raises FrameError for anything else."""
    fmt = _FORMATS.get(msg.arbitration_id)
    if fmt is None or msg.is_extended_id:
        raise FrameError(f"unknown frame id 0x{msg.arbitration_id:x}")
    data = bytes(msg.data)
    if len(data) not in (fmt.size, _on_the_bus(fmt.size)):
        raise FrameError(
            f"frame 0x{msg.arbitration_id:x}: {len(data)} bytes, expected {fmt.size}"
            f" (or {_on_the_bus(fmt.size)} padded)"
        )
    version, *values = fmt.unpack(data[: fmt.size])
    if version != VERSION:
        raise FrameError(f"frame 0x{msg.arbitration_id:x}: version {version}, expected {VERSION}")
    floats = [v for v in values if isinstance(v, float)]
    if not all(math.isfinite(v) for v in floats):
        raise FrameError(f"frame 0x{msg.arbitration_id:x}: a value is not finite")
    ident = msg.arbitration_id
    if ident == SETPOINT_ID:
        return Setpoint(values[0], tuple(values[1:4]))
    if ident == RESET_ID:
        if values[1] != RESET_MAGIC:
            raise FrameError("RESET frame without its magic number: ignored")
        return Reset(values[0])
    if ident in (CONTROLLER_HEARTBEAT_ID, ROBOT_HEARTBEAT_ID):
        return Heartbeat(values[0], from_robot=ident == ROBOT_HEARTBEAT_ID)
    if ident == STATE_ID:
        seq, tick, *rest = values
        status, safety = rest[6], rest[7]
        if status not in (FOLLOWING, HOLDING, STOPPED) or safety not in (SAFETY_OK, SAFETY_FORCE):
            raise FrameError(f"STATE frame with status {status}, safety {safety}")
        return State(seq, tick, tuple(rest[0:3]), tuple(rest[3:6]), status, safety)
    seq, reason = values
    if reason not in (OUTSIDE_WORKSPACE, STEP_TOO_LARGE, STOPPED_REFUSAL):
        raise FrameError(f"REFUSED frame with reason {reason}")
    return Refused(seq, reason)
