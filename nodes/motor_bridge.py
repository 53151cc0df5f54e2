"""Motor bridge: cmd_vel → the robot profile's limits → wheel speeds → a backend, with safety overrides.

It holds the latest command and re-sends it at `rate_hz`; it sends zero instead when the command is
older than `cmd_timeout_s` (watchdog), when the fault monitor's e-stop is engaged, or when the e-stop
heartbeat is missing/stale (`require_estop`). Every command it holds is published on `wheel_cmd` with
the stamp of the scan it derives from and that scan's age — the end of the latency pipeline.

Backends:
- `sim`: wheel_cmd is what sim_world integrates.
- `opencr`: the TurtleBot 3's OpenCR board (DYNAMIXEL Protocol 2.0 through the official dynamixel-sdk,
  `locus_runtime.opencr` has the control table). One worker thread owns the port, so serial I/O never
  holds up the cmd_vel handler: it enables torque on connect, writes an incrementing heartbeat byte
  every `heartbeat_s` (the firmware zeroes the wheels after 0.5 s without one), writes cmd_velocity
  (× 100) when it changes and with every heartbeat, and reads position / velocity / IMU / battery in
  one block at `read_hz` for `wheel_state`, `imu` and `battery`. A timeout is retried and counted; a
  lost port (USB unplugged) or repeated timeouts raise a Fault on `faults` and the worker reconnects
  with backoff. Every (re)connect starts from zero: a command held from before it never reaches
  the wheels, only a fresh cmd_vel does; and if the node stops refreshing the command (a stuck main
  thread), the worker writes zero itself. On exit it writes zero, then turns torque off.
"""
from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable, Literal, Protocol

import numpy as np

from locus_runtime import messages as m
from locus_runtime import opencr as oc
from locus_runtime.config import ConfigError
from locus_runtime.dynamics import wheel_speeds
from locus_runtime.node import Node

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


def next_slot(due: float, period: float, now: float) -> float:
    """The next time on a fixed schedule: a late slot is caught up (the rate holds), one over a period late skipped."""
    due += period
    return now if due < now - period else due


class LinkError(Exception):
    """The port is gone or the board stopped answering."""


class OpenCRBackend:
    """The OpenCR through dynamixel-sdk, owned by one worker thread (see the module docstring)."""

    def __init__(self, params: Params, profile, hold_s: float, clock: Callable[[], float], log: Callable[..., None]):
        import dynamixel_sdk  # noqa: PLC0415 - only the opencr backend needs them
        import serial  # noqa: PLC0415

        self.sdk = dynamixel_sdk
        self.io_errors = (OSError, ValueError, serial.SerialException)
        self.packets = dynamixel_sdk.PacketHandler(2.0)
        self.p, self.profile, self.hold_s = params, profile, hold_s
        self.clock, self.log = clock, log
        # handed to the node's thread, which publishes them: the worker never waits on Zenoh or serialisation
        self.readings: deque[tuple[float, oc.OpenCRState]] = deque(maxlen=100)
        self.link_events: deque[tuple[float, bool, str]] = deque(maxlen=100)  # (t, ok, message)
        self.epoch = 0
        self.stats = {"connects": 0, "reads": 0, "writes": 0, "timeouts": 0, "device_errors": 0, "link_losses": 0}
        self.port = None
        self._target = (oc.ZERO_CMD, 0, -math.inf)  # (cmd block, epoch, monotonic time of send)
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="opencr", daemon=True)
        self._thread.start()

    def send(self, v: float, omega: float, epoch: int) -> None:
        data = oc.cmd_velocity(v, omega, self.profile).data
        with self._lock:
            changed = data != self._target[0] or epoch != self._target[1]
            self._target = (data, epoch, time.monotonic())
        if changed:
            self._wake.set()

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=5.0)

    # ---- worker ----

    def _run(self) -> None:
        delay, reported = self.p.reconnect_min_s, False
        while not self._stop.is_set():
            try:
                self._connect()
            except LinkError as exc:
                self._drop()
                if not reported:
                    self._link(False, f"cannot open {self.p.port}: {exc}")
                    reported = True
                self._stop.wait(delay)
                delay = min(2 * delay, self.p.reconnect_max_s)
                continue
            if reported:
                self._link(True, f"{self.p.port} reconnected")
            delay, reported = self.p.reconnect_min_s, False
            try:
                self._serve()
            except Exception as exc:  # noqa: BLE001 - a lost link, or a bug: either way report and reconnect
                self.stats["link_losses"] += 1
                self._drop()
                reason = str(exc) if isinstance(exc, LinkError) else f"{type(exc).__name__}: {exc}"
                self._link(False, f"{self.p.port}: {reason}")
                reported = True
        if self.port is not None:
            try:  # stop the wheels, then let them go
                self._write(oc.CMD_VELOCITY, oc.ZERO_CMD)
                self._write(oc.TORQUE_ENABLE, b"\x00")
            except LinkError as exc:
                self.log("shutdown_write_failed", level="error", reason=str(exc))
            self._drop()

    def _link(self, ok: bool, message: str) -> None:
        self.log("serial_recovered" if ok else "serial_error", level="info" if ok else "error", message=message)
        self.link_events.append((self.clock(), ok, message))

    def _connect(self) -> None:
        self.port = self.sdk.PortHandler(self.p.port)
        try:
            if not self.port.setBaudRate(self.p.baud):
                raise LinkError(f"baud rate {self.p.baud} not supported")
        except self.io_errors as exc:
            raise LinkError(str(exc)) from exc
        self._txn(self.packets.ping, self.port, self.p.device_id)
        self.heartbeat = (self._read(oc.HEARTBEAT, 1)[0] + 1) % 256  # differ from what the board last saw
        self._write(oc.CMD_VELOCITY, oc.ZERO_CMD)
        self._write(oc.TORQUE_ENABLE, b"\x01")
        self.written = oc.ZERO_CMD
        self.stats["connects"] += 1
        with self._lock:
            self.epoch += 1
        self.log("opencr_connected", port=self.p.port, epoch=self.epoch)

    def _drop(self) -> None:
        if self.port is not None and self.port.ser is not None:
            try:
                self.port.closePort()
            except self.io_errors:
                pass
        self.port = None

    def _serve(self) -> None:
        """Heartbeat (then the command) every heartbeat_s, the command as soon as it changes, state at read_hz."""
        read_period = 1.0 / self.p.read_hz
        next_beat = next_read = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            with self._lock:
                data, epoch, sent_t = self._target
            if epoch != self.epoch or now - sent_t > self.hold_s:  # pre-reconnect, or the node stopped sending
                data = oc.ZERO_CMD
            beat = now >= next_beat
            if beat:
                self._write(oc.HEARTBEAT, bytes([self.heartbeat]))
                self.heartbeat = (self.heartbeat + 1) % 256
                next_beat = next_slot(next_beat, self.p.heartbeat_s, now)
            if beat or data != self.written:  # re-sent with each beat: the firmware forgets it after a timeout
                self._write(oc.CMD_VELOCITY, data)
                self.written = data
            if now >= next_read:
                self.readings.append((self.clock(), oc.unpack_state(self._read(oc.STATE_ADDR, oc.STATE_SIZE))))
                next_read = next_slot(next_read, read_period, now)
            self._wake.wait(max(0.0, min(next_beat, next_read) - time.monotonic()))
            self._wake.clear()

    def _read(self, addr: int, length: int) -> bytes:
        data = self._txn(self.packets.readTxRx, self.port, self.p.device_id, addr, length, expect=length)
        self.stats["reads"] += 1
        return bytes(data)

    def _write(self, addr: int, data: bytes) -> None:
        self._txn(self.packets.writeTxRx, self.port, self.p.device_id, addr, len(data), list(data))
        self.stats["writes"] += 1

    def _txn(self, fn, *args, expect: int | None = None):
        """One SDK transaction; a timeout or a corrupt reply is retried `retries` times and counted.

        Status packets carry no sequence number: the late reply to a timed-out request can be taken for the
        next one's. A read answered with the wrong number of bytes is such a mix-up, and retried too.
        """
        sdk = self.sdk
        for _ in range(self.p.retries + 1):
            try:
                out = fn(*args)
            except self.io_errors as exc:
                raise LinkError(f"{type(exc).__name__}: {exc}") from exc
            *value, result, error = out  # ping/read: (value, result, error); write: (result, error)
            if result == sdk.COMM_SUCCESS and (expect is None or len(value[0]) == expect):
                if error:
                    self.stats["device_errors"] += 1
                    self.log("opencr_status_error", level="warn", error=self.packets.getRxPacketError(error))
                return value[0] if value else None
            if result not in (sdk.COMM_SUCCESS, sdk.COMM_RX_TIMEOUT, sdk.COMM_RX_CORRUPT):
                raise LinkError(self.packets.getTxRxResult(result))
            self.stats["timeouts"] += 1
        raise LinkError(f"no valid answer from ID {self.p.device_id} after {self.p.retries + 1} tries")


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
        self.pub_fault.put(m.make("locus_msgs/msg/Fault", t, "", severity=2, source=self.name, code=SERIAL_FAULT,
                                  message=message, active=not ok))

    def teardown(self) -> None:
        if hasattr(self, "backend"):
            self.backend.send(0.0, 0.0, self.epoch)
            self.backend.close()
            if isinstance(self.backend, OpenCRBackend):
                self.log("opencr_stats", **self.backend.stats)


NODE = MotorBridge

if __name__ == "__main__":
    NODE.main()
