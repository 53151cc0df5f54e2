"""The fast candidate evaluator computes exactly the eager `certificate_values` (issue 12).

h, V, h′ and V′ of `CandidateEvaluator` agree with `lookahead.evaluate_candidates` (the eager torch
function training differentiates) within 1e-5, relative where |x| > 1, on stored scans: for the
shipped checkpoints, for randomly initialised bounded and unbounded models, after the weights or the
bounds change, and at batch sizes that split into several chunks. The scans are stored
(tests/data/fast_path_scans.npz) so the comparison does not move when the world generator does;
`python tests/test_fast_path.py` rewrites them.
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import with_random_residuals
from locus_runtime import lookahead
from locus_runtime.certificates import (Bounds, Certificates, StateCertificates, default_checkpoint, load_checkpoint,
                                        squash)
from locus_runtime.lookahead import CandidateEvaluator, candidate_motions, evaluate_candidates
from locus_runtime.profiles import load_profile

SCANS = Path(__file__).parent / "data" / "fast_path_scans.npz"
PROFILES = ("paper", "turtlebot3_burger", "turtlebot3_waffle_pi")
TOLERANCE = 1e-5


def make_scans(n: int = 40, seed: int = 7) -> dict[str, np.ndarray]:
    """Per profile, n scans + goals: half at the worlds' start poses, half part-way to the goal
    (nearer obstacles and the goal, where h and V's bearing term are most sensitive)."""
    from locus_runtime.evaluation import observe  # noqa: PLC0415
    from locus_runtime.world import Worlds, paper_scenarios  # noqa: PLC0415

    rng, out = np.random.default_rng(seed), {}
    for name in PROFILES:
        profile = load_profile(name)
        worlds = Worlds(paper_scenarios(n, seed, profile.world))
        idx = np.arange(n)
        poses = worlds.starts.copy()
        half = idx >= n // 2
        frac = rng.uniform(0.3, 0.98, half.sum())[:, None]
        poses[half, :2] += frac * (worlds.goals[half] - poses[half, :2])
        poses[half, 2] = rng.uniform(-np.pi, np.pi, half.sum())
        obs = observe(worlds, poses, idx, profile)
        out[f"{name}_points"] = obs.points.astype(np.float32)
        out[f"{name}_goals"] = obs.goal.astype(np.float32)
    return out


@pytest.fixture(scope="module")
def scans():
    return dict(np.load(SCANS))


def assert_same(fast, eager):
    for name in ("h", "V", "h_next", "V_next"):
        ours, ref = getattr(fast, name), getattr(eager, name)
        assert ours.shape == ref.shape, name
        err = np.abs(ours - ref) / np.maximum(1.0, np.abs(ref))
        assert err.max() <= TOLERANCE, f"{name}: largest difference {err.max():.2e}"


def motions_of(profile):
    return candidate_motions(profile.grid(), profile.control_dt)


@pytest.mark.parametrize("name", PROFILES)
def test_shipped_checkpoints(scans, name):
    profile = load_profile(name)
    model, _ = load_checkpoint(default_checkpoint(name))  # equivalence only: no profile check needed
    points, goals = scans[f"{name}_points"], scans[f"{name}_goals"]
    evaluate = CandidateEvaluator(model, motions_of(profile))
    assert_same(evaluate(points, goals), evaluate_candidates(model, points, goals, motions_of(profile)))
    for i in range(0, len(points), 7):  # batch of one, as the controller runs it
        assert_same(evaluate(points[i:i + 1], goals[i:i + 1]),
                    evaluate_candidates(model, points[i:i + 1], goals[i:i + 1], motions_of(profile)))


@pytest.mark.parametrize("bounds", [Bounds(0.05, 0.15, 20.0, 28.3), None], ids=["bounded", "unbounded"])
def test_random_models_in_and_beyond_the_squash(scans, bounds):
    torch.manual_seed(0)
    # residuals of order 1 against bounds of 0.05–0.15: the squash's saturated part is exercised too
    model = with_random_residuals(Certificates(0.2, bounds=bounds), std=1.0)
    profile = load_profile("paper")
    points, goals = scans["paper_points"], scans["paper_goals"]
    eager = evaluate_candidates(model, points, goals, motions_of(profile))
    assert_same(CandidateEvaluator(model, motions_of(profile))(points, goals), eager)
    if bounds is not None:  # the squash bit: some residuals sit well outside (−below, above)
        assert (np.abs(eager.h - (0.2 - np.linalg.norm(points, axis=-1).min(1))) > 0.04).any()


def test_follows_changed_weights_and_bounds(scans):
    torch.manual_seed(1)
    model = with_random_residuals(Certificates(0.2, bounds=Bounds(0.05, 0.15, 20.0, 28.3)))
    profile = load_profile("paper")
    points, goals = scans["paper_points"][:5], scans["paper_goals"][:5]
    evaluate = CandidateEvaluator(model, motions_of(profile))
    before = evaluate(points, goals)
    with torch.no_grad():  # what an optimiser step does: in place
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    after = evaluate(points, goals)
    assert np.abs(after.h_next - before.h_next).max() > 1e-3
    assert_same(after, evaluate_candidates(model, points, goals, motions_of(profile)))
    model.bounds = Bounds(0.02, 0.05, 5.0, 3.0)
    assert_same(evaluate(points, goals), evaluate_candidates(model, points, goals, motions_of(profile)))
    model.train()
    evaluate(points * 0.9, goals)  # re-derives (new version) without switching the model to eval
    assert model.training


def test_batches_that_split_into_chunks(scans):
    profile = load_profile("paper")
    model, _ = load_checkpoint(default_checkpoint("paper"))
    points, goals = scans["paper_points"], scans["paper_goals"]
    n = 2 * lookahead.CHUNK + 3
    points, goals = np.concatenate([points] * 2)[:n], np.concatenate([goals] * 2)[:n]
    evaluate = CandidateEvaluator(model, motions_of(profile))
    assert_same(evaluate(points, goals), evaluate_candidates(model, points, goals, motions_of(profile)))
    # float64 input, as the simulator produces it, gives the same numbers
    assert_same(evaluate(points.astype(np.float64), goals.astype(np.float64)),
                evaluate_candidates(model, points, goals, motions_of(profile)))


def test_squash_with_equal_bounds_is_the_two_sided_formula():
    """The one-branch form for below == above (every shipped checkpoint) gives the same values and
    gradients as the two-sided `where`, on both sides and where it saturates."""
    x = torch.linspace(-3.0, 3.0, 1001, requires_grad=True)
    ours = squash(x, 0.05, 0.05)
    (ours_grad,) = torch.autograd.grad(ours.sum(), x)
    ref = torch.where(x >= 0, 0.05 * torch.tanh(x / 0.05), 0.05 * torch.tanh(x / 0.05))
    (ref_grad,) = torch.autograd.grad(ref.sum(), x)
    assert torch.equal(ours, ref) and torch.equal(ours_grad, ref_grad)


@pytest.mark.parametrize("bounds", [Bounds(0.05, 0.15, 20.0, 28.3, heading_gain=1.0), Bounds(0.05, 0.05, 20.0, 28.3),
                                    None], ids=["heading_gain", "equal_bounds", "unbounded"])
def test_V_is_its_documented_formula(bounds):
    """V(ρ, φ) = ½ r_V(V_ω(ρ̃, sin φ, cos φ))² + ρ² + ½(1 − cos φ)(1 + kρ²), written out plainly, gives
    exactly `Certificates.V`'s values and the weights' gradients (what training uses); the goal's
    gradient to rounding (ρ is computed once, so its two uses' gradients add before the norm's backward).
    V is written for the fewest traced ops."""
    torch.manual_seed(2)
    model = with_random_residuals(Certificates(0.2, bounds=bounds), std=1.0)
    goal = (torch.randn(64, 73, 2) * 8.0).requires_grad_()
    rho = goal.norm(dim=-1)
    sin, cos = goal[..., 1] / rho, goal[..., 0] / rho
    seen = rho if bounds is None else bounds.goal_reach * torch.tanh(rho / bounds.goal_reach)
    residual = model.clf_net(torch.stack([seen, sin, cos], -1)).squeeze(-1)
    if bounds is not None:
        b = bounds.v_bound
        residual = torch.where(residual >= 0, b * torch.tanh(residual / b), b * torch.tanh(residual / b))
    k = 0.0 if bounds is None else bounds.heading_gain
    heading = 0.5 * (1 - cos) * (1 + k * rho**2) if k else 0.5 * (1 - cos)
    ref = 0.5 * residual**2 + rho**2 + heading
    ours = model.V(goal)
    (goal_grad, *grads), (ref_goal_grad, *ref_grads) = (
        torch.autograd.grad(v.sum(), [goal, *model.clf_net.parameters()]) for v in (ours, ref))
    assert torch.equal(ours, ref)
    assert all(torch.equal(a, b) for a, b in zip(grads, ref_grads))
    torch.testing.assert_close(goal_grad, ref_goal_grad, rtol=1e-6, atol=1e-6)


def test_inputs_of_any_layout_and_the_callers_settings(scans):
    """Read-only, reversed and list inputs give the same values, without a warning; the evaluator works
    with the caller's TorchScript optimisation off, and leaves it and the thread count as they were."""
    profile = load_profile("paper")
    model, _ = load_checkpoint(default_checkpoint("paper"))
    points, goals = scans["paper_points"][:3], scans["paper_goals"][:3]
    ref = evaluate_candidates(model, points, goals, motions_of(profile))
    optimize, threads = torch._C._get_graph_executor_optimize(), torch.get_num_threads()
    torch._C._set_graph_executor_optimize(False)
    try:
        evaluate = CandidateEvaluator(model, motions_of(profile))  # derives (traces) with the caller's flag off
        read_only = points.copy()
        read_only.setflags(write=False)
        reversed_points = np.ascontiguousarray(points[:, ::-1])[:, ::-1]  # negative strides
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            for p in (read_only, reversed_points, points.tolist()):
                assert_same(evaluate(p, goals.tolist()), ref)
        assert torch._C._get_graph_executor_optimize() is False
    finally:
        torch._C._set_graph_executor_optimize(optimize)
    evaluate(points, goals)
    assert torch._C._get_graph_executor_optimize() == optimize and torch.get_num_threads() == threads


def test_refuses_a_model_it_cannot_fold():
    profile = load_profile("paper")
    evaluate = CandidateEvaluator(StateCertificates(0.2), motions_of(profile))
    with pytest.raises(TypeError, match="StateCertificates"):
        evaluate(np.ones((1, 32, 2)), np.ones((1, 2)))


if __name__ == "__main__":
    SCANS.parent.mkdir(exist_ok=True)
    np.savez_compressed(SCANS, **make_scans())
    print(f"wrote {SCANS}")
