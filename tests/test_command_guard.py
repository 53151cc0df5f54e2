"""The motor bridge's command guard (sender identity + CBF filter) and the sim plant's firmware heartbeat stop."""
import json
import os
import signal
import threading
import time
from collections import defaultdict

import numpy as np
import pytest

from locus_runtime import messages as m
from locus_runtime.bus import TOPICS, Bus
from locus_runtime.command_filter import ACCEPT_CBF, ACCEPT_LEAST, ACCEPT_ZERO, Certificate, check_command
from locus_runtime.launcher import Launcher
from locus_runtime.node import load_graph
from locus_runtime.profiles import load_profile

SCALE = (2.0, 6.0)
GRID = np.array([[0.0, 0.0], [0.5, -3.0], [0.5, 0.0], [0.5, 3.0], [2.0, 0.0]])


def cert(h: float, h_next) -> Certificate:
    return Certificate(h, GRID, np.asarray(h_next, dtype=np.float64))


# ---- command_filter ----

def test_a_command_violating_the_cbf_condition_is_rejected_while_a_satisfying_one_passes():
    c = cert(-0.5, [-0.5, -0.4, -0.2, -0.36, 0.1])  # (1 − 0.3)·h = −0.35
    assert not check_command((2.0, 0.0), c, 0.3, SCALE).accepted
    assert not check_command((0.5, 0.0), c, 0.3, SCALE).accepted
    ok = check_command((0.5, -3.0), c, 0.3, SCALE)
    assert ok.accepted and ok.reason == ACCEPT_CBF and ok.index == 1


def test_the_least_violating_candidate_passes_when_none_satisfies():
    c = cert(0.2, [0.3, 0.25, 0.4, 0.21, 0.5])  # 0.7·h = 0.14: every candidate violates, index 3 least
    least = check_command((0.5, 3.0), c, 0.3, SCALE)
    assert least.accepted and least.reason == ACCEPT_LEAST and least.index == 3
    assert not check_command((0.5, -3.0), c, 0.3, SCALE).accepted
    assert not check_command((2.0, 0.0), c, 0.3, SCALE).accepted


def test_zero_always_passes_and_off_grid_commands_never_do():
    c = cert(0.2, [9.0, 9.0, 9.0, 9.0, 9.0])
    assert check_command((0.0, 0.0), c, 0.3, SCALE).reason == ACCEPT_ZERO
    safe = cert(-1.0, [-1.0] * 5)
    assert check_command((0.5, 0.0), safe, 0.3, SCALE).accepted
    assert not check_command((0.5, 0.01), safe, 0.3, SCALE).accepted  # between grid points: no certified h'
    assert not check_command((1.0, 0.0), safe, 0.3, SCALE).accepted


def test_certificate_from_message_is_validated():
    msg = m.make("locus_msgs/msg/CertificateState", 1.0, "base_link", h=-0.5, v=1.0, goal_range=1.0,
                 candidate_v=GRID[:, 0].tolist(), candidate_omega=GRID[:, 1].tolist(), h_next=[-0.5] * 5,
                 v_next=[1.0] * 5, goal_bearing=0.0, cbf_feasible=True, stale_scan=False, scan_age_s=0.0,
                 scan_seq=1, compute_ms=1.0)
    assert Certificate.from_msg(msg).grid.shape == (5, 2)
    msg.h_next = np.array([-0.5, float("nan"), 0, 0, 0])
    with pytest.raises(ValueError, match="non-finite"):
        Certificate.from_msg(msg)
    msg.h_next = np.array([-0.5])
    with pytest.raises(ValueError, match="candidates"):
        Certificate.from_msg(msg)


# ---- the running sim graph ----

class SimRun:
    """configs/sim.yaml on bug_trap, this test watching sim_status, wheel_state, wheel_cmd and faults."""

    def __init__(self, tmp_path):
        self.graph = load_graph("configs/sim.yaml").replace(scenario="bug_trap", robot="guard")
        self.launcher = Launcher(self.graph, sink=lambda line: None, run_dir=tmp_path)
        self.bus = None
        self.lock = threading.Lock()
        self.got = defaultdict(list)  # topic → [(monotonic, msg)]

    def __enter__(self):
        self.launcher.start()
        self.bus = Bus(self.graph.robot, self.launcher.endpoint)
        for topic in ("sim_status", "wheel_state", "wheel_cmd", "faults"):
            self.bus.subscribe(topic, lambda raw, topic=topic: self.on(topic, raw))
        return self

    def on(self, topic, raw):
        msg = raw.decode()
        with self.lock:
            self.got[topic].append((time.monotonic(), msg))

    def last(self, topic):
        with self.lock:
            return self.got[topic][-1][1] if self.got[topic] else None

    def wait_sim_time(self, t: float, timeout: float = 90.0) -> None:
        deadline = time.monotonic() + timeout
        while (s := self.last("sim_status")) is None or s.sim_time < t:
            assert time.monotonic() < deadline, "\n".join(self.launcher.lines)
            assert not [p for p in self.launcher.dead() if p.name != "motor_bridge"], "\n".join(self.launcher.lines)
            time.sleep(0.02)

    def proc(self, name):
        return next(p for p in self.launcher.procs if p.name == name)

    def event(self, name, event):
        for line in self.proc(name).tail:
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            if rec.get("event") == event:
                return rec
        return None

    def __exit__(self, *exc):
        try:
            if self.bus is not None:
                self.bus.close()
        finally:
            self.launcher.stop()


@pytest.mark.timeout(240)
def test_an_intruders_cmd_vel_never_reaches_the_wheels(tmp_path):
    """The issue's experiment: a second session publishes well-formed cmd_vel v = 2, ω = 0 at 200 Hz for 4 s."""
    with SimRun(tmp_path) as run:
        run.wait_sim_time(1.0)
        with Bus(run.graph.robot, run.launcher.endpoint) as intruder:
            pub = intruder.publisher("cmd_vel", block=True)
            assert pub.wait_matched(5)
            t_end = time.monotonic() + 4.0
            while time.monotonic() < t_end:
                pub.put(m.twist_stamped(run.last("sim_status").sim_time, 2.0, 0.0))
                time.sleep(0.005)
            sent = pub.sent
        run.wait_sim_time(run.last("sim_status").sim_time + 1.0)
        status = run.last("sim_status")
        run.bus.close()
        run.launcher.stop()
        guard = run.event("motor_bridge", "command_guard")
        faults = [msg for _, msg in run.got["faults"] if msg.code == "motor/command_rejected"]
    print(f"intruder sent {sent}; bridge {guard}; min clearance {status.min_clearance:.3f} m; "
          f"faults {[(f.active, f.message[:60]) for f in faults]}")
    assert not status.collided and status.min_clearance > 0.2
    assert guard is not None and guard["guard"] is True, "\n".join(run.proc("motor_bridge").tail)
    assert guard["rejected"].get("unidentified") == sent >= 400  # every intruder sample, none taken
    assert faults and faults[0].active and faults[0].source == "motor_bridge"


@pytest.mark.timeout(240)
def test_a_killed_motor_bridge_stops_the_simulated_wheels_within_the_firmware_heartbeat(tmp_path):
    """The OpenCR rule in the plant: zero once no wheel_cmd (the heartbeat) came for 0.5 s, i.e. by 0.5 s + one step."""
    with SimRun(tmp_path) as run:
        run.wait_sim_time(0.5)
        deadline = time.monotonic() + 60
        while not (s := run.last("wheel_state")) or abs(s.left_velocity) + abs(s.right_velocity) < 1.0:
            assert time.monotonic() < deadline, "the robot never drove"
            time.sleep(0.01)
        bridge = run.proc("motor_bridge")
        os.kill(bridge.pid, signal.SIGKILL)
        bridge.popen.wait(10)
        run.wait_sim_time(m.stamp_seconds(run.last("wheel_state").header.stamp) + 1.5)
        # the bridge's last wheel_cmd (its clock, sim time) was sent before the kill: the kill is no earlier
        t_kill = max(m.stamp_seconds(msg.header.stamp) for _, msg in run.got["wheel_cmd"])
        states = [msg for _, msg in run.got["wheel_state"] if m.stamp_seconds(msg.header.stamp) > t_kill]
        lost = run.event("sim_world", "heartbeat_lost")
    dt = load_profile(run.graph.profile).sim_dt
    zero = next(m.stamp_seconds(s.header.stamp) for s in states if s.left_velocity == 0 == s.right_velocity)
    after = [s for s in states if m.stamp_seconds(s.header.stamp) >= zero]
    stop_s = zero - dt - t_kill  # a wheel_state is stamped at the end of the step whose wheels it reports
    print(f"wheels zero {stop_s:.3f} s (sim) after the bridge's last wheel_cmd; sim_world: {lost}")
    assert lost is not None and lost["silent_s"] <= 0.5 + dt + 1e-6  # from the last heartbeat: 0.5 s + one step
    # from the last heartbeat sent (the bridge's clock): the same, plus how far the bridge's view of sim
    # time lags the plant's; on a loaded machine that reached 4 steps, so allow one control period
    assert stop_s <= 0.5 + 0.1 + 1e-6
    assert all(s.left_velocity == 0 == s.right_velocity for s in after)


@pytest.mark.timeout(240)
def test_an_intruder_forging_the_supervisors_identity_is_still_held_to_the_certificate(tmp_path):
    """Source info is the publisher's claim: copied from a sniffed supervisor sample, it passes the sender
    check. The CBF filter still refuses v = 2, ω = 0 whenever the certificate of the scan does not allow it."""
    import zenoh

    with SimRun(tmp_path) as run:
        run.wait_sim_time(1.0)
        with Bus(run.graph.robot, run.launcher.endpoint) as intruder:
            seen = {}
            intruder.session.declare_subscriber(intruder.key("cmd_vel"),
                                                lambda s: s.source_info and seen.setdefault("id", s.source_info.source_id))
            intruder.subscribe("certificates", lambda raw: seen.__setitem__("stamp", raw.decode().header.stamp))
            pub = intruder.session.declare_publisher(
                intruder.key("cmd_vel"), encoding=zenoh.Encoding(m.encoding_for(TOPICS["cmd_vel"])),
                congestion_control=zenoh.CongestionControl.BLOCK)
            deadline = time.monotonic() + 10
            while not {"id", "stamp"} <= set(seen):
                assert time.monotonic() < deadline, "never saw the supervisor's commands"
                time.sleep(0.01)
            sent, t_end = 0, time.monotonic() + 4.0
            while time.monotonic() < t_end:
                msg = m.twist_stamped(m.stamp_seconds(seen["stamp"]), 2.0, 0.0)
                pub.put(m.encode(msg), source_info=zenoh.SourceInfo(seen["id"], sent))
                sent += 1
                time.sleep(0.005)
        run.wait_sim_time(run.last("sim_status").sim_time + 1.0)
        status = run.last("sim_status")
        run.bus.close()
        run.launcher.stop()
        guard = run.event("motor_bridge", "command_guard")
    print(f"forger sent {sent}; bridge {guard}; min clearance {status.min_clearance:.3f} m, collided {status.collided}")
    assert guard is not None and "unidentified" not in guard["rejected"]  # the forgery passed the sender check
    assert guard["rejected"].get("cbf", 0) > 0  # ... and the certificate refused some
    assert not status.collided
