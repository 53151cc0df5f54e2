"""Training: loss pieces match the controller, a tiny run learns, checkpoints round-trip and refuse
the wrong profile, and the shipped checkpoints load for their profiles."""
import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from conftest import with_random_residuals
from locus_runtime.baselines.state_cbf import StateCBFPolicy
from locus_runtime.certificates import (Certificates, CheckpointMismatch, StateCertificates, default_checkpoint,
                                        load_checkpoint, metadata_for, save_checkpoint)
from locus_runtime.controller import HybridController
from locus_runtime.lookahead import CandidateValues, candidate_motions, certificate_values
from locus_runtime.profiles import load_profile
from locus_runtime.training import (GoToGoal, TrainConfig, goal_cost,
                                    observation_values, observe_states, train, training_scenario, uniform_poses)
from locus_runtime.world import Worlds

torch.set_num_threads(1)
PAPER = load_profile("paper")
TINY = TrainConfig(epochs=3, samples=300, refresh_every=2, refresh_samples=100, batch_size=32)


def _samples(n=40, seed=0):
    scenario = training_scenario(PAPER)
    return scenario, observe_states(Worlds([scenario]), uniform_poses(PAPER, n, np.random.default_rng(seed)), PAPER)


def test_goal_cost_matches_the_controller():
    torch.manual_seed(0)
    model = with_random_residuals(Certificates(PAPER.collision_margin))
    _, data = _samples()
    motions = candidate_motions(PAPER.grid(), PAPER.control_dt)
    with torch.no_grad():
        vals = certificate_values(model, torch.as_tensor(data.points), torch.as_tensor(data.goals).float(), motions)
        ours = goal_cost(PAPER, *vals, torch.as_tensor(PAPER.grid()).norm(dim=1)).numpy()
    h, v, hn, vn = (x.numpy().astype(np.float64) for x in vals)
    controller = HybridController(PAPER)
    cand = CandidateValues(h, v, hn, vn, np.linalg.norm(data.goals, axis=1))
    np.testing.assert_allclose(ours, controller.goal_cost(cand, controller.cbf_violation(cand)), rtol=1e-4, atol=1e-4)


def test_per_sample_candidates_match_the_full_grid_lookahead():
    torch.manual_seed(1)
    model = with_random_residuals(Certificates(PAPER.collision_margin))
    _, data = _samples(16)
    motions = candidate_motions(PAPER.grid(), PAPER.control_dt)
    cand = np.random.default_rng(0).integers(0, len(motions), (16, 5))
    with torch.no_grad():
        points, goal = torch.as_tensor(data.points), torch.as_tensor(data.goals).float()
        h, v, hn, vn = certificate_values(model, points, goal, motions)
        h2, v2, hn2, vn2 = observation_values(model, points, goal, motions[torch.as_tensor(cand)])
    rows = np.arange(16)[:, None]
    torch.testing.assert_close(h2, h, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(hn2, hn[rows, cand], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(vn2, vn[rows, cand], rtol=1e-4, atol=1e-5)


def test_labels_come_from_true_clearance_and_rollouts_stay_in_the_room():
    scenario, data = _samples(500)
    inside = data.clearance < 0
    assert inside.any() and (data.clearance >= PAPER.safe_distance).any()
    # a robot inside an obstacle sees every lidar point at its own position
    assert np.allclose(data.points[inside], 0.0)
    from locus_runtime.training import rollout_poses
    poses = rollout_poses(GoToGoal(PAPER), scenario, PAPER, 8, np.random.default_rng(0), 2.0)
    assert len(poses) > 8 and (np.abs(poses[:, :2]) <= PAPER.world.room_half + 1e-6).all()


def test_training_reduces_the_loss_from_a_bad_start():
    bad = Certificates(PAPER.collision_margin)
    with torch.no_grad():
        bad.cbf_head[-1].bias.fill_(2.0)  # h > 0 (unsafe) almost everywhere: large safe-set loss
    result = train(PAPER, TINY, init=bad)
    first, last = result.history[0], result.history[-1]
    assert len(result.history) == TINY.epochs
    assert last["train_loss"] < 0.5 * first["train_loss"]
    assert last["val_safe_acc"] > first["val_safe_acc"] or last["val_safe_acc"] == 1.0
    assert result.metrics["train_samples"] + result.metrics["val_samples"] > TINY.samples  # refreshed


def test_checkpoint_round_trip_and_mismatch(tmp_path):
    result = train(PAPER, TrainConfig(epochs=1, samples=100, batch_size=32))
    path = tmp_path / "locus.pt"
    save_checkpoint(path, result.model, metadata_for(PAPER, command="test", seed=0, kind="locus"))
    loaded, meta = load_checkpoint(path, PAPER)
    _, data = _samples(8)
    with torch.no_grad():
        torch.testing.assert_close(loaded.h(torch.as_tensor(data.points)), result.model.h(torch.as_tensor(data.points)))
    assert meta["command"] == "test"
    with pytest.raises(CheckpointMismatch, match="turtlebot3_burger"):
        load_checkpoint(path, load_profile("turtlebot3_burger"))


def test_state_cbf_trains_and_drives():
    result = train(PAPER, TrainConfig(kind="state_cbf", epochs=2, samples=200, refresh_every=1, refresh_samples=50))
    assert isinstance(result.model, StateCertificates)
    from locus_runtime.evaluation import run_episodes
    from locus_runtime.world import paper_scenarios
    ep = run_episodes(StateCBFPolicy(PAPER, model=result.model), Worlds(paper_scenarios(3, 5, PAPER.world)),
                      PAPER, episode_s=1.0)
    assert ep.n == 3 and np.isfinite(ep.trajectories).all()


def test_train_command_writes_checkpoint_metrics_and_plot(tmp_path):
    from locus_runtime.cli import app
    out = tmp_path / "run"
    res = CliRunner().invoke(app, ["train", "--profile", "paper", "--out", str(out), "--epochs", "2",
                                   "--samples", "200", "--seed", "3"])
    assert res.exit_code == 0, res.output
    model, meta = load_checkpoint(out / "locus.pt", PAPER)
    assert meta["seed"] == 3 and meta["epochs"] == 2 and meta["command"].startswith("locus train --profile paper")
    metrics = json.loads((out / "locus_metrics.json").read_text())
    assert len(metrics["history"]) == 2 and metrics["train_env_seed"] == meta["train_env_seed"]
    assert (out / "locus_loss.png").stat().st_size > 1000
    assert metrics["wall_s"] > 0 and metrics["cpu_s"] > 0


def test_train_prints_plain_progress_lines_to_a_log(tmp_path):
    """Not a TTY (a log file, CI): rich draws nothing until the end, so plain epoch lines go to stderr."""
    import subprocess  # noqa: PLC0415
    import sys  # noqa: PLC0415

    proc = subprocess.run([sys.executable, "-c", "from locus_runtime.cli import main; main()", "train", "--profile", "paper", "--out",
                           str(tmp_path / "run"), "--epochs", "2", "--samples", "200"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "train paper/locus: epoch 1/2 loss" in proc.stderr and "epoch 2/2" in proc.stderr, proc.stderr[-2000:]


@pytest.mark.parametrize("profile,kind", [("paper", "locus"), ("turtlebot3_burger", "locus"), ("paper", "state_cbf")])
def test_shipped_checkpoints_load_for_their_profiles(profile, kind):
    path = default_checkpoint(profile, kind)
    model, meta = load_checkpoint(path, load_profile(profile))
    assert meta["kind"] == kind and meta["command"].startswith(f"locus train --profile {profile}")
    assert isinstance(model, StateCertificates if kind == "state_cbf" else Certificates)
    assert (path.parent / f"{kind}_metrics.json").is_file()
