"""Training of the learned certificates (paper §V-A, REFERENCE §2), readable top to bottom.

Protocol: one static training environment (a fixed seed of `paper_scenarios`), a dataset of uniform
state samples plus nominal-controller rollouts, labels from the TRUE clearance (safe ≥ safe_distance,
unsafe ≤ collision_margin), 10 % validation, refreshed with learned-controller rollouts every few
epochs. Loss, per batch:

    a1 · mean ReLU(ε_h + h) on safe  +  a2 · mean ReLU(ε_h − h) on unsafe
    + a3 · mean ReLU(margin + min_u cost(u)) on non-unsafe  +  l2 · Σ‖W‖²

where cost(u) is the controller's own goal-seeking cost (λ1‖u‖ + λ2(V' − α_V V) +
λ3[h' − (1 − α_h)h]₊) with h', V' from the differentiable lookahead.

Speed: evaluating all K candidates with gradients costs ≈ 160 ms per batch of 64 on one core. The
gradient of a minimum is the gradient of its argmin, so each sample keeps its `keep_candidates`
cheapest candidates (recomputed over the full grid, without gradients, at every data refresh) and
the batch loss takes the minimum over those — an upper bound on the full-grid minimum that is
equal to it while the argmin stays in the set. Reported validation metrics use the full grid.

`kind="state_cbf"` trains the state-based baseline h(x) the same way; its lookahead moves the state
with the dynamics instead of moving lidar points. Pure math: no files, no printing (the `locus train`
command writes the checkpoint, metrics and plots).
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Callable, Literal

import numpy as np
import torch

from locus_runtime.baselines.state_cbf import StateCBFPolicy
from locus_runtime.certificates import Certificates, StateCertificates
from locus_runtime.dynamics import compose, goal_in_body
from locus_runtime.evaluation import run_episodes
from locus_runtime.lidar import scan_points
from locus_runtime.lookahead import CandidateEvaluator, candidate_motions
from locus_runtime.policy import LocusPolicy, Observation
from locus_runtime.profiles import RobotProfile
from locus_runtime.world import Scenario, Worlds, paper_scenarios

TRAIN_ENV_SEED = 2022  # seed of the one training environment (not among the evaluation seeds)
OBSERVE_CHUNK = 2048  # ray casts per call: bounds the (N, rays, segments) intermediates


@dataclass(frozen=True)
class TrainConfig:
    kind: Literal["locus", "state_cbf"] = "locus"
    epochs: int = 72
    samples: int = 10_000  # initial dataset size (train + validation)
    seed: int = 0
    env_seed: int = TRAIN_ENV_SEED
    rollout_fraction: float = 0.5  # share of the initial samples taken from nominal rollouts
    rollout_s: float = 5.0  # length of each data-collection rollout
    val_fraction: float = 0.1
    refresh_every: int = 10  # epochs between learned-controller rollout refreshes
    refresh_samples: int = 500
    max_samples: int = 20_000
    batch_size: int = 64
    lr: float = 1e-3
    safe_weight: float = 100.0  # a1
    unsafe_weight: float = 100.0  # a2
    descent_weight: float = 1.0  # a3
    eps_h: float = 0.01
    descent_margin: float = 0.1
    l2_weight: float = 1e-4
    keep_candidates: int = 4


# ---------------------------------------------------------------- data


@dataclass
class StateSamples:
    """Labelled states of the training environment and what the robot observes there."""

    poses: np.ndarray  # (N, 3) world pose
    points: np.ndarray  # (N, R, 2) lidar points in base_link
    goals: np.ndarray  # (N, 2) goal in the robot frame
    clearance: np.ndarray  # (N,) true signed distance to the nearest obstacle
    candidates: np.ndarray = None  # (N, keep) indices of the cheapest candidate inputs

    def __len__(self) -> int:
        return len(self.poses)

    def take(self, idx) -> "StateSamples":
        cand = None if self.candidates is None else self.candidates[idx]
        return StateSamples(self.poses[idx], self.points[idx], self.goals[idx], self.clearance[idx], cand)

    @staticmethod
    def concat(parts: list["StateSamples"]) -> "StateSamples":
        return StateSamples(*(np.concatenate([getattr(p, f) for p in parts])
                              for f in ("poses", "points", "goals", "clearance")))


def training_scenario(profile: RobotProfile, env_seed: int = TRAIN_ENV_SEED) -> Scenario:
    """The single static environment the certificates are trained in."""
    return paper_scenarios(1, env_seed, profile.world)[0]


def observe_states(world: Worlds, poses: np.ndarray, profile: RobotProfile) -> StateSamples:
    """Ray-cast and measure true clearance at poses (N, 3) in the one-environment `world`."""
    parts = []
    for i in range(0, len(poses), OBSERVE_CHUNK):
        p = poses[i:i + OBSERVE_CHUNK]
        env = np.zeros(len(p), dtype=np.int64)
        parts.append(StateSamples(
            poses=p,
            points=scan_points(world, p, profile.lidar, env=env).astype(np.float32),
            goals=goal_in_body(p, world.goals[env]),
            clearance=world.clearance(p[None, :, :2])[0]))
    return StateSamples.concat(parts)


def uniform_poses(profile: RobotProfile, n: int, rng: np.random.Generator) -> np.ndarray:
    half = profile.world.room_half
    return np.column_stack([rng.uniform(-half, half, (n, 2)), rng.uniform(-np.pi, np.pi, n)])


class GoToGoal:
    """Nominal controller for rollout data: turn toward the goal, drive when facing it; blind to obstacles."""

    name = "go_to_goal"

    def __init__(self, profile: RobotProfile, turn_fraction: float = 0.5):
        self.profile, self.turn_fraction = profile, turn_fraction  # share of the bearing turned per step

    def reset(self, n: int, seed: int) -> None:
        pass

    def act(self, obs: Observation, idx: np.ndarray) -> np.ndarray:
        bearing = np.arctan2(obs.goal[:, 1], obs.goal[:, 0])
        rho = np.linalg.norm(obs.goal, axis=1)
        v = self.profile.v_max * np.clip(np.cos(bearing), 0, 1) * np.minimum(1.0, rho)
        w = np.clip(self.turn_fraction * bearing / self.profile.control_dt, -self.profile.omega_max,
                    self.profile.omega_max)
        return np.column_stack([v, w])


def rollout_poses(policy, scenario: Scenario, profile: RobotProfile, n_robots: int, rng: np.random.Generator,
                  rollout_s: float) -> np.ndarray:
    """Poses visited (at the control rate) by `policy` from random safe starts in `scenario`."""
    world = Worlds([scenario])
    starts = []
    while len(starts) < n_robots:
        cand = uniform_poses(profile, 4 * n_robots, rng)
        ok = world.clearance(cand[None, :, :2])[0] >= profile.world.start_clearance
        starts.extend(cand[ok])
    worlds = Worlds([dataclasses.replace(scenario, start=tuple(map(float, s))) for s in starts[:n_robots]])
    episodes = run_episodes(policy, worlds, profile, seed=int(rng.integers(2**31)), episode_s=rollout_s)
    traj = episodes.trajectories
    moved = np.ones(traj.shape[:2], dtype=bool)
    moved[1:] = (traj[1:] != traj[:-1]).any(-1)  # rows after an episode ended repeat the last pose
    return traj[moved]


def collect(policy, scenario: Scenario, profile: RobotProfile, n: int, rng: np.random.Generator,
            rollout_s: float) -> StateSamples:
    """n labelled samples drawn from rollouts of `policy` (more rollouts until they visit n poses)."""
    steps = max(1, int(rollout_s / profile.control_dt))
    poses = []
    while sum(map(len, poses)) < n:
        poses.append(rollout_poses(policy, scenario, profile, max(8, 2 * n // steps + 1), rng, rollout_s))
    poses = np.concatenate(poses)
    poses = poses[rng.permutation(len(poses))[:n]]
    return observe_states(Worlds([scenario]), poses, profile)


def split(data: StateSamples, val_fraction: float, rng: np.random.Generator) -> tuple[StateSamples, StateSamples]:
    order = rng.permutation(len(data))
    n_val = int(round(val_fraction * len(data)))
    return data.take(order[n_val:]), data.take(order[:n_val])


# ---------------------------------------------------------------- lookahead and loss


def into_frames(xy: torch.Tensor, motion: torch.Tensor) -> torch.Tensor:
    """Points (B, M, 2) seen from a per-sample set of predicted poses (B, S, 3) → (B, S, M, 2)."""
    c, s = torch.cos(motion[..., 2:3]), torch.sin(motion[..., 2:3])
    d = xy[:, None] - motion[:, :, None, :2]
    return torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def observation_values(model: Certificates, points: torch.Tensor, goal: torch.Tensor, motion: torch.Tensor):
    """h (B,), V (B,), h' (B, S), V' (B, S) for a per-sample candidate set `motion` (B, S, 3)."""
    b, s = motion.shape[:2]
    h = model.h(points)
    h_next = model.h(into_frames(points, motion).flatten(0, 1)).view(b, s)
    return h, model.V(goal), h_next, model.V(into_frames(goal[:, None], motion)[:, :, 0])


def state_values(model: StateCertificates, poses: torch.Tensor, goal_world: torch.Tensor, motion: torch.Tensor):
    """State-CBF baseline: h (B,), V (B,), h' (B, S), V' (B, S); the state moves by `motion` (B, S, 3)."""
    poses_np, motion_np, goal_np = (x.detach().double().numpy() for x in (poses, motion, goal_world))
    nxt = compose(poses_np[:, None], motion_np)
    goal_now = torch.as_tensor(goal_in_body(poses_np, goal_np), dtype=torch.float32)
    goal_next = torch.as_tensor(goal_in_body(nxt, goal_np[:, None]), dtype=torch.float32)
    return (model.h(poses), model.V(goal_now), model.h(torch.as_tensor(nxt, dtype=torch.float32)),
            model.V(goal_next))


def leaky(x: torch.Tensor, leak: float) -> torch.Tensor:
    return torch.maximum(x, leak * x)


def goal_cost(profile: RobotProfile, h, V, h_next, V_next, u_norm: torch.Tensor) -> torch.Tensor:
    """The controller's goal-seeking penalty cost (`HybridController.goal_cost`) in differentiable torch.

    h, V (B,); h', V' (B, S); u_norm the candidates' ‖u‖, (S,) or (B, S).
    """
    cfg = profile.controller
    l1, l2, l3 = cfg.goal_lambdas
    clf = V_next - cfg.alpha_v * V[:, None]
    clf_term = clf if cfg.clf_term == "linear" else leaky(clf, cfg.leak)
    return l1 * u_norm + l2 * clf_term + l3 * leaky(h_next - (1 - cfg.alpha_h) * h[:, None], cfg.leak)


def loss_terms(cfg: TrainConfig, profile: RobotProfile, h, V, h_next, V_next, u_norm, clearance) -> dict:
    """The training loss split into its terms (tensors) plus label-accuracy diagnostics (floats)."""
    safe = clearance >= profile.safe_distance
    unsafe = clearance <= profile.collision_margin
    zero = h.new_zeros(())
    safe_term = cfg.safe_weight * torch.relu(cfg.eps_h + h[safe]).mean() if safe.any() else zero
    unsafe_term = cfg.unsafe_weight * torch.relu(cfg.eps_h - h[unsafe]).mean() if unsafe.any() else zero
    best = goal_cost(profile, h, V, h_next, V_next, u_norm).amin(1)
    descent = torch.relu(cfg.descent_margin + best[~unsafe])
    descent_term = cfg.descent_weight * descent.mean() if (~unsafe).any() else zero
    return {
        "safe": safe_term, "unsafe": unsafe_term, "descent": descent_term,
        "safe_acc": float((h[safe] < 0).float().mean()) if safe.any() else float("nan"),
        "unsafe_acc": float((h[unsafe] > 0).float().mean()) if unsafe.any() else float("nan"),
        "descent_ok": float((descent == 0).float().mean()) if (~unsafe).any() else float("nan"),
    }


def l2_penalty(model: torch.nn.Module) -> torch.Tensor:
    return sum((p**2).sum() for name, p in model.named_parameters() if name.endswith("weight"))


class Learner:
    """Binds model, profile and candidate grid: evaluates the certificates on batches of samples."""

    def __init__(self, model, profile: RobotProfile, scenario: Scenario):
        self.model, self.profile = model, profile
        self.state_based = isinstance(model, StateCertificates)
        grid = torch.as_tensor(profile.grid(), dtype=torch.float32)
        self.motions = candidate_motions(profile.grid(), profile.control_dt)
        self.evaluate = CandidateEvaluator(model, self.motions)
        self.u_norm = grid.norm(dim=1)
        self.goal_world = torch.as_tensor(scenario.goal, dtype=torch.float32)

    def values(self, batch: StateSamples, cand: np.ndarray):
        """h, V, h', V' of `batch` for candidate indices `cand` (B, S)."""
        motion = self.motions[torch.as_tensor(np.asarray(cand))]
        if self.state_based:
            poses = torch.as_tensor(batch.poses, dtype=torch.float32)
            return state_values(self.model, poses, self.goal_world.expand(len(batch), 2), motion)
        return observation_values(self.model, torch.as_tensor(batch.points), torch.as_tensor(batch.goals,
                                  dtype=torch.float32), motion)

    def all_candidates(self, n: int) -> np.ndarray:
        return np.tile(np.arange(len(self.motions)), (n, 1))

    def full_grid_costs(self, data: StateSamples, chunk: int = 32) -> tuple[torch.Tensor, ...]:
        """h, V, h', V' and goal cost (N, K) over the whole candidate grid, without gradients."""
        if not self.state_based:  # the controller's compiled evaluator (re-traced as the weights change)
            cv = self.evaluate(data.points, data.goals)
            vals = tuple(torch.as_tensor(x, dtype=torch.float32) for x in (cv.h, cv.V, cv.h_next, cv.V_next))
            return (*vals, goal_cost(self.profile, *vals, self.u_norm))
        out = []
        with torch.inference_mode():
            for i in range(0, len(data), chunk):
                part = data.take(slice(i, i + chunk))
                vals = self.values(part, self.all_candidates(len(part)))
                out.append((*vals, goal_cost(self.profile, *vals, self.u_norm)))
        return tuple(torch.cat(x) for x in zip(*out))

    def select_candidates(self, data: StateSamples, keep: int) -> None:
        """Store in `data` each sample's `keep` cheapest candidates (the argmin of the L_g minimum)."""
        if self.state_based:  # the state network is tiny: always use the whole grid
            data.candidates = self.all_candidates(len(data))
            return
        cost = self.full_grid_costs(data)[-1]
        data.candidates = cost.topk(min(keep, cost.shape[1]), dim=1, largest=False).indices.numpy()

    def policy(self):
        """The learned controller, for refresh rollouts."""
        if self.state_based:
            return StateCBFPolicy(self.profile, model=self.model)
        return LocusPolicy(self.profile, model=self.model)


# ---------------------------------------------------------------- training loop


@dataclass
class TrainResult:
    model: torch.nn.Module
    history: list[dict]  # one row per epoch: train/validation loss terms
    metrics: dict  # final full-grid validation metrics, dataset sizes, wall time
    scenario: Scenario = field(repr=False, default=None)


def evaluate(learner: Learner, cfg: TrainConfig, data: StateSamples, full_grid: bool = False) -> dict:
    """Loss terms and diagnostics on `data` without gradients: over each sample's kept candidates, or
    over the whole candidate grid (`full_grid`, what the controller minimises over)."""
    with torch.inference_mode():
        if full_grid:
            *vals, _ = learner.full_grid_costs(data)
            u_norm = learner.u_norm
        else:
            vals = learner.values(data, data.candidates)
            u_norm = learner.u_norm[torch.as_tensor(data.candidates)]
        terms = loss_terms(cfg, learner.profile, *vals, u_norm, torch.as_tensor(data.clearance))
    out = {k: float(v) for k, v in terms.items()}
    out["loss"] = out["safe"] + out["unsafe"] + out["descent"]
    return out


def train(profile: RobotProfile, cfg: TrainConfig = TrainConfig(),
          progress: Callable[[int, dict], None] | None = None, init: torch.nn.Module | None = None) -> TrainResult:
    """Train certificates for `profile`; `progress(epoch, row)` is called after every epoch.

    `init` starts from given weights (fine-tuning) instead of a fresh initialisation.
    """
    start, cpu_start = time.perf_counter(), time.process_time()
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    scenario = training_scenario(profile, cfg.env_seed)
    world = Worlds([scenario])
    model = (StateCertificates if cfg.kind == "state_cbf" else Certificates)(profile.collision_margin)
    if init is not None:
        model.load_state_dict(init.state_dict())
    learner = Learner(model, profile, scenario)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)

    # 1. initial dataset: uniform states + nominal-controller rollouts, 10 % held out
    n_rollout = int(cfg.samples * cfg.rollout_fraction)
    data = StateSamples.concat([
        observe_states(world, uniform_poses(profile, cfg.samples - n_rollout, rng), profile),
        collect(GoToGoal(profile), scenario, profile, n_rollout, rng, cfg.rollout_s),
    ])
    train_set, val_set = split(data, cfg.val_fraction, rng)

    history = []
    for epoch in range(cfg.epochs):
        # 2. every refresh_every epochs: add learned-controller rollouts (up to max_samples)
        if epoch > 0 and epoch % cfg.refresh_every == 0:
            room = cfg.max_samples - len(train_set) - len(val_set)
            if room > 0:
                model.eval()
                new = collect(learner.policy(), scenario, profile, min(cfg.refresh_samples, room), rng, cfg.rollout_s)
                new_train, new_val = split(new, cfg.val_fraction, rng)
                train_set = StateSamples.concat([train_set, new_train])
                val_set = StateSamples.concat([val_set, new_val])
        if epoch % cfg.refresh_every == 0:
            model.eval()
            learner.select_candidates(train_set, cfg.keep_candidates)
            learner.select_candidates(val_set, cfg.keep_candidates)

        # 3. one pass of minibatch gradient descent
        model.train()
        sums: dict[str, float] = {}
        order = rng.permutation(len(train_set))
        n_batches = 0
        for i in range(0, len(order), cfg.batch_size):
            batch = train_set.take(order[i:i + cfg.batch_size])
            u_norm = learner.u_norm[torch.as_tensor(batch.candidates)]
            terms = loss_terms(cfg, profile, *learner.values(batch, batch.candidates), u_norm,
                               torch.as_tensor(batch.clearance))
            l2 = cfg.l2_weight * l2_penalty(model)
            loss = terms["safe"] + terms["unsafe"] + terms["descent"] + l2
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            n_batches += 1
            for k, v in {**terms, "l2": l2, "loss": loss}.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach() if torch.is_tensor(v) else v)
        row = {"epoch": epoch + 1, "samples": len(train_set) + len(val_set),
               **{f"train_{k}": v / n_batches for k, v in sums.items()}}

        # 4. validation (kept candidates; the full grid once at the end)
        model.eval()
        row.update({f"val_{k}": v for k, v in evaluate(learner, cfg, val_set).items()})
        history.append(row)
        if progress is not None:
            progress(epoch, row)

    model.eval()
    final = history[-1] if history else {}
    metrics = {
        "kind": cfg.kind,
        "train_env_seed": cfg.env_seed,
        "train_samples": len(train_set),
        "val_samples": len(val_set),
        "final_train": {k[6:]: v for k, v in final.items() if k.startswith("train_")},
        "final_val_full_grid": evaluate(learner, cfg, val_set, full_grid=True),
        "wall_s": time.perf_counter() - start,
        "cpu_s": time.process_time() - cpu_start,  # every thread of this process: > wall_s when it used several
        "config": dataclasses.asdict(cfg),
    }
    return TrainResult(model, history, metrics, scenario)
