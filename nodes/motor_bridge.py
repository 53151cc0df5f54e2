"""Motor bridge: cmd_vel → the robot profile's limits → wheel speeds → a backend, with safety overrides.

It holds the latest command and re-sends it at `rate_hz`; it sends zero instead when the command is
older than `cmd_timeout_s` (watchdog), when the fault monitor's e-stop is engaged, or when the e-stop
heartbeat is missing/stale (`require_estop`). Every command it holds is published on `wheel_cmd` with
the stamp of the scan it derives from and that scan's age — the end of the latency pipeline.

Backends:
- `sim`: wheel_cmd is what sim_world integrates.
- `opencr`: the TurtleBot 3's OpenCR board (DYNAMIXEL Protocol 2.0 through the official dynamixel-sdk),
  driven by `locus_runtime.opencr_link.OpenCRBackend`, a worker thread that owns the port (heartbeat,
  cmd_velocity, state reads, reconnects), so serial I/O never holds up the cmd_vel handler. This node
  publishes its readings as `wheel_state`, `imu` and `battery` and its link losses as Faults.
  Every (re)connect starts from zero: a command held from before it never reaches the wheels, only
  a fresh cmd_vel does. On exit it writes zero, then turns torque off.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

from locus_runtime import messages as m
from locus_runtime import opencr as oc
from locus_runtime.config import ConfigError
from locus_runtime.dynamics import wheel_speeds
from locus_runtime.node import Node
from locus_runtime.opencr_link import OpenCRBackend

SERIAL_FAULT = "motor/serial_error"


@dataclass(frozen=True)
class Params:
    backend: Literal["sim", "opencr"] = "sim"
    rate_hz: float = 50.0
    cmd_timeout_s: float = 0.25
    require_estop: bool = True
    estop_timeout_s: float = 1.0
    # opencr backend
    port: str = "/dev/ttyACM0"
    baud: int = oc.BAUD
    device_id: int = oc.DEVICE_ID
    read_hz: float = 20.0
    heartbeat_s: float = oc.HEARTBEAT_PERIOD_S
    retries: int = 3  # further tries of a timed-out transaction before the link counts as lost
    reconnect_min_s: float = 0.1  # backoff between reconnect attempts, doubling up to reconnect_max_s
    reconnect_max_s: float = 2.0

    def __post_init__(self):
        if self.read_hz < 20:
            raise ConfigError(f"read_hz: must be >= 20 (odometry and the fault monitor expect wheel_state at "
                              f">= 20 Hz), got {self.read_hz}")
        if not 0 < self.heartbeat_s < oc.HEARTBEAT_TIMEOUT_S:
            raise ConfigError(f"heartbeat_s: must be in (0, {oc.HEARTBEAT_TIMEOUT_S}): the firmware zeroes the "
                              f"wheels when the heartbeat stops changing for {oc.HEARTBEAT_TIMEOUT_S} s")
        if self.baud <= 0:
            raise ConfigError(f"baud: must be positive, got {self.baud}")
        if not 0 <= self.device_id <= 252:
            raise ConfigError(f"device_id: must be a DYNAMIXEL ID in 0..252, got {self.device_id}")
        if self.retries < 0:
            raise ConfigError("retries: must be >= 0")
        if not 0 < self.reconnect_min_s <= self.reconnect_max_s:
            raise ConfigError("reconnect_min_s: must be positive and <= reconnect_max_s")


class Backend(Protocol):
    epoch: int  # bumps at every (re)connect of the device

    def send(self, v: float, omega: float, epoch: int) -> None:
        """Command (v, ω), already within the profile; ignored (zero sent) unless `epoch` is current."""

    def close(self) -> None:
        """Stop the motors and release the device."""


class SimBackend:
    """The simulator reads the bridge's own wheel_cmd topic: nothing else to drive."""

    epoch = 0

    def send(self, v: float, omega: float, epoch: int) -> None:
        pass

    def close(self) -> None:
        pass


class MotorBridge(Node):
    Params = Params

    @property
    def rate_hz(self) -> float:
        return self.params.rate_hz

    def setup(self) -> None:
        self.cmd = np.zeros(2)
        self.cmd_t = None  # clock time the command was received
        self.source_stamp = 0.0
        self.source_age_ms = math.nan
        self.limited = False
        self.estop_engaged = False
        self.estop_reason = ""
        self.estop_t = None
        self.zero_reason = ""
        self.epoch = 0  # the backend connection the held command belongs to
        self.pub = self.publisher("wheel_cmd", block=True)
        self.backend: Backend = SimBackend()
        self.subscribe("cmd_vel", self.on_cmd)
        self.subscribe("estop", self.on_estop)
        if self.params.backend == "opencr":
            self.ticks = (oc.TickUnwrapper(), oc.TickUnwrapper())
            self.pub_state = {k: self.publisher(k) for k in ("wheel_state", "imu", "battery")}
            self.pub_fault = self.publisher("faults", block=True)
            hold_s = self.params.cmd_timeout_s + 2.0 / self.params.rate_hz  # the node re-sends at rate_hz
            self.backend = OpenCRBackend(self.params, self.profile, hold_s, self.clock.now, self.log)

    def sync_epoch(self) -> None:
        """A (re)connected device starts from zero: the held command is dropped until a fresh one arrives."""
        if self.backend.epoch != self.epoch:
            self.epoch = self.backend.epoch
            self.cmd_t = None

    def on_cmd(self, msg, raw) -> None:
        v, w = m.twist_command(msg)
        if not (math.isfinite(v) and math.isfinite(w)):
            raise ValueError("non-finite cmd_vel")
        self.sync_epoch()
        u = self.profile.clip(np.array([v, w]))
        self.limited = not np.allclose(u, [v, w])
        self.cmd, self.cmd_t = u, self.clock.now()
        self.source_stamp = m.stamp_seconds(msg.header.stamp)
        self.source_age_ms = (time.monotonic_ns() - raw.origin_ns) / 1e6 if raw.origin_ns is not None else math.nan
        self.apply()

    def on_estop(self, msg, raw) -> None:
        if msg.engaged != self.estop_engaged:
            self.log("estop", level="warn" if msg.engaged else "info", engaged=msg.engaged, reason=msg.reason)
        self.estop_engaged, self.estop_reason, self.estop_t = bool(msg.engaged), msg.reason, self.clock.now()
        if self.estop_engaged:
            self.apply()

    def override(self) -> str:
        """Why the held command must not reach the wheels ('' if it may)."""
        now = self.clock.now()
        if self.estop_engaged:
            return f"estop: {self.estop_reason}"
        if self.params.require_estop and (self.estop_t is None or now - self.estop_t > self.params.estop_timeout_s):
            return "no e-stop heartbeat"
        if self.cmd_t is None or now - self.cmd_t > self.params.cmd_timeout_s:
            return "watchdog: cmd_vel stale"
        return ""

    def apply(self) -> None:
        self.sync_epoch()
        reason = self.override()
        if reason != self.zero_reason:
            self.log("zeroed" if reason else "driving", level="warn" if reason else "info", reason=reason)
            self.zero_reason = reason
        u = np.zeros(2) if reason else self.cmd
        left, right = wheel_speeds(u, self.profile.wheel_radius, self.profile.wheel_separation)
        self.backend.send(float(u[0]), float(u[1]), self.epoch)
        msg = m.make("locus_msgs/msg/WheelCommand", self.clock.now(), "base_link", v=float(u[0]), omega=float(u[1]),
                     left_velocity=float(left), right_velocity=float(right),
                     estop=self.estop_engaged or reason == "no e-stop heartbeat",
                     watchdog=reason.startswith("watchdog"), limited=self.limited,
                     source_stamp=m.time_msg(self.source_stamp), source_age_ms=float(self.source_age_ms))
        self.pub.put(msg)

    def tick(self) -> None:
        self.apply()
        if isinstance(self.backend, OpenCRBackend):
            while self.backend.readings:
                self.publish_state(*self.backend.readings.popleft())
            while self.backend.link_events:
                self.publish_fault(*self.backend.link_events.popleft())

    def publish_state(self, t: float, state: oc.OpenCRState) -> None:
        left, right = (unwrap(raw) for unwrap, raw in zip(self.ticks, state.ticks))
        self.pub_state["wheel_state"].put(m.make(
            "locus_msgs/msg/WheelState", t, "base_link", left_ticks=left, right_ticks=right,
            left_position=left * oc.RAD_PER_TICK, right_position=right * oc.RAD_PER_TICK,
            left_velocity=state.wheel_velocity[0], right_velocity=state.wheel_velocity[1]))
        self.pub_state["imu"].put(m.imu_reading(t, state.orientation, state.angular_velocity,
                                                state.linear_acceleration))
        self.pub_state["battery"].put(m.battery_state(t, state.battery_voltage, state.battery_percentage / 100,
                                                      present=state.battery_voltage > oc.BATTERY_PRESENT_V))

    def publish_fault(self, t: float, ok: bool, message: str) -> None:
        self.pub_fault.put(m.fault(t, self.name, SERIAL_FAULT, message, not ok))

    def teardown(self) -> None:
        if hasattr(self, "backend"):
            self.backend.send(0.0, 0.0, self.epoch)
            self.backend.close()
            if isinstance(self.backend, OpenCRBackend):
                self.log("opencr_stats", **self.backend.stats)


NODE = MotorBridge

if __name__ == "__main__":
    NODE.main()
