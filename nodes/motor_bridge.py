"""Motor bridge: cmd_vel → the robot profile's limits → wheel speeds → a backend, with safety overrides.

It holds the latest command and re-sends it at `rate_hz`; it sends zero instead when the command is
older than `cmd_timeout_s` (watchdog), when the fault monitor's e-stop is engaged, or when the e-stop
heartbeat is missing/stale (`require_estop`). Every command it holds is published on `wheel_cmd` with
the stamp of the scan it derives from and that scan's age — the end of the latency pipeline.

Backends: `sim` (wheel_cmd is what sim_world integrates). The OpenCR backend for TurtleBot 3
(DYNAMIXEL protocol 2.0, cmd_velocity block at address 150, heartbeat at 19) arrives with the
hardware issue and plugs in as another `Backend`.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

from locus_runtime import messages as m
from locus_runtime.dynamics import wheel_speeds
from locus_runtime.node import Node


@dataclass(frozen=True)
class Params:
    backend: Literal["sim"] = "sim"
    rate_hz: float = 50.0
    cmd_timeout_s: float = 0.25
    require_estop: bool = True
    estop_timeout_s: float = 1.0


class Backend(Protocol):
    def send(self, left: float, right: float) -> None:
        """Command wheel angular velocities (rad/s)."""

    def close(self) -> None:
        """Stop the motors and release the device."""


class SimBackend:
    """The simulator reads the bridge's own wheel_cmd topic: nothing else to drive."""

    def send(self, left: float, right: float) -> None:
        pass

    def close(self) -> None:
        pass


BACKENDS = {"sim": SimBackend}


class MotorBridge(Node):
    Params = Params

    @property
    def rate_hz(self) -> float:
        return self.params.rate_hz

    def setup(self) -> None:
        self.backend: Backend = BACKENDS[self.params.backend]()
        self.cmd = np.zeros(2)
        self.cmd_t = None  # clock time the command was received
        self.source_stamp = 0.0
        self.source_age_ms = math.nan
        self.limited = False
        self.estop_engaged = False
        self.estop_reason = ""
        self.estop_t = None
        self.zero_reason = ""
        self.pub = self.publisher("wheel_cmd", block=True)
        self.subscribe("cmd_vel", self.on_cmd)
        self.subscribe("estop", self.on_estop)

    def on_cmd(self, msg, raw) -> None:
        v, w = m.twist_command(msg)
        if not (math.isfinite(v) and math.isfinite(w)):
            raise ValueError("non-finite cmd_vel")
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
        reason = self.override()
        if reason != self.zero_reason:
            self.log("zeroed" if reason else "driving", level="warn" if reason else "info", reason=reason)
            self.zero_reason = reason
        u = np.zeros(2) if reason else self.cmd
        left, right = wheel_speeds(u, self.profile.wheel_radius, self.profile.wheel_separation)
        self.backend.send(float(left), float(right))
        msg = m.make("locus_msgs/msg/WheelCommand", self.clock.now(), "base_link", v=float(u[0]), omega=float(u[1]),
                     left_velocity=float(left), right_velocity=float(right),
                     estop=self.estop_engaged or reason == "no e-stop heartbeat",
                     watchdog=reason.startswith("watchdog"), limited=self.limited,
                     source_stamp=m.time_msg(self.source_stamp), source_age_ms=float(self.source_age_ms))
        self.pub.put(msg)

    def tick(self) -> None:
        self.apply()

    def teardown(self) -> None:
        if hasattr(self, "backend"):
            self.backend.send(0.0, 0.0)
            self.backend.close()


NODE = MotorBridge

if __name__ == "__main__":
    NODE.main()
