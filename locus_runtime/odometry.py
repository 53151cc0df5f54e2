"""Dead reckoning from wheel encoder ticks, optionally with the IMU's yaw for heading.

Each update turns the tick deltas into wheel speeds, wheel speeds into (v, ω) with
`dynamics.body_twist`, replaces ω by the IMU's yaw rate when one is given (wheel slip corrupts
heading first), and composes the exact constant-input arc (`dynamics.step`) — the same kinematics
the simulator and the lookahead use. Tick deltas are taken modulo 2^32, so the OpenCR's int32
present_position wrapping at ±2^31 costs nothing (and an already unwrapped count works as well).
"""
from __future__ import annotations

import math

import numpy as np

from locus_runtime.dynamics import body_twist, step
from locus_runtime.opencr import tick_delta


def wrap(angle: float) -> float:
    return math.atan2(math.sin(angle), math.cos(angle))


class WheelOdometry:
    def __init__(self, wheel_radius: float, separation: float, ticks_per_rev: int = 4096,
                 pose: tuple[float, float, float] = (0.0, 0.0, 0.0)):
        self.wheel_radius = wheel_radius
        self.separation = separation
        self.rad_per_tick = 2 * math.pi / ticks_per_rev
        self.pose = np.asarray(pose, dtype=np.float64)
        self.twist = np.zeros(2)
        self._last: tuple[float, int, int, float | None] | None = None

    def update(self, t: float, left_ticks: int, right_ticks: int, imu_yaw: float | None = None) -> np.ndarray:
        """Integrate to time t; returns the pose (x, y, θ) in the odom frame."""
        if self._last is None:
            self._last = (t, left_ticks, right_ticks, imu_yaw)
            return self.pose
        t0, l0, r0, yaw0 = self._last
        dt = t - t0
        if dt <= 0:
            return self.pose
        wheels = np.array([tick_delta(l0, left_ticks), tick_delta(r0, right_ticks)], dtype=np.float64) \
            * self.rad_per_tick / dt
        twist = body_twist(wheels, self.wheel_radius, self.separation)
        if imu_yaw is not None and yaw0 is not None:
            twist[1] = wrap(imu_yaw - yaw0) / dt
        self.pose = step(self.pose[None], twist[None], dt)[0]
        self.twist = twist
        self._last = (t, left_ticks, right_ticks, imu_yaw)
        return self.pose
