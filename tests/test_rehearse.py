"""`locus rehearse`: the real TurtleBot graph against the byte-exact fakes, as a user runs it."""
import json
import os
import subprocess
import sys

import pytest

from locus_runtime.config import ConfigError
from locus_runtime.node import load_graph, validate_graph
from locus_runtime.rehearsal import FAKE, rehearsal_graph

LOCUS = [os.path.join(os.path.dirname(sys.executable), "locus")]  # the installed console script


def test_rehearsal_graph_points_the_hardware_nodes_at_the_fakes(tmp_path):
    hardware = load_graph("turtlebot3_burger")
    g = rehearsal_graph(hardware, "tb3_room", tmp_path / "dev", lidar_model="lds02")
    validate_graph(g)
    assert g.nodes["lidar"].params["port"] == str(tmp_path / "dev" / "ttyUSB0")
    assert g.nodes["lidar"].params["model"] == "lds02"
    assert g.nodes["motor_bridge"].params["port"] == str(tmp_path / "dev" / "ttyACM0")
    assert g.nodes["motor_bridge"].params["backend"] == "opencr"
    fake = g.nodes[FAKE]
    assert fake.params["lidar_model"] == "lds02" and not fake.required
    assert set(fake.params["start_after"]) == set(hardware.nodes)
    assert g.bus.endpoint.endswith(":0")  # never the robot's fixed port
    # everything else of the hardware graph is kept as it is
    for name in ("certificate_evaluator", "supervisor", "fault_monitor"):
        assert g.nodes[name].params == hardware.nodes[name].params
    # odom = world, as in `locus sim`: odometry starts at the scenario's start, with its goal
    assert g.nodes["odometry"].params == {**hardware.nodes["odometry"].params, "initial_pose": [-1.4, 0.0, 0.0],
                                          "goal": [1.0, 0.0]}


def test_rehearsal_needs_a_lidar_driver_and_an_opencr_bridge(tmp_path):
    sim = load_graph("sim")
    with pytest.raises(ConfigError, match="lds_driver"):
        rehearsal_graph(sim.replace(scenario="tb3_room"), "tb3_room", tmp_path)


def _rehearse(tmp_path, *args, timeout=240):
    out = tmp_path / "out.json"
    proc = subprocess.run([*LOCUS, "rehearse", "--headless", "--json", str(out), "--out", str(tmp_path / "run"), *args],
                          cwd=tmp_path, capture_output=True, text=True, timeout=timeout)
    assert out.is_file(), proc.stdout + proc.stderr
    outcome = json.loads(out.read_text())
    return proc, outcome


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_burger_rehearsal_reaches_the_goal_and_its_recording_checks(tmp_path):
    """LDS-01 at 5 Hz through the real driver, the OpenCR through dynamixel-sdk; then `locus check` re-runs
    the recording, stale (motion-compensated) certificates included, without divergence."""
    rec = tmp_path / "burger.mcap"
    proc, outcome = _rehearse(tmp_path, "--profile", "turtlebot3_burger", "--record", str(rec))
    assert proc.returncode == 0 and outcome["reached"] and not outcome["collided"], proc.stderr[-3000:]
    assert all(code == 0 for code in outcome["exit_codes"].values()), outcome["exit_codes"]
    counters = outcome["node_counters"]
    assert counters["lidar"]["sent"]["scan"] >= 5 * outcome["time_s"] * 0.8  # 5 Hz, the LDS-01's own rate
    assert counters["motor_bridge"]["sent"]["wheel_state"] >= 20 * outcome["time_s"] * 0.8
    check = subprocess.run([*LOCUS, "check", str(rec), "--json", str(tmp_path / "check.json")], cwd=tmp_path,
                           capture_output=True, text=True, timeout=180)
    report = json.loads((tmp_path / "check.json").read_text())
    assert check.returncode == 0 and report["diverged"] == 0, (report["mismatches"], report["differences"][:3])
    assert report["compared"] > 0 and not report["notes"], report["notes"]


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_waffle_pi_rehearsal_with_an_lds02_reaches_the_goal(tmp_path):
    proc, outcome = _rehearse(tmp_path, "--profile", "turtlebot3_waffle_pi", "--lidar", "lds02")
    assert proc.returncode == 0 and outcome["reached"] and not outcome["collided"], proc.stderr[-3000:]
    assert outcome["profile"] == "turtlebot3_waffle_pi"
