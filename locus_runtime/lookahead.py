"""Approximate one-step lookahead (paper §IV-A): predict o_{t+1}, g_{t+1} for every candidate input.

The motion T_u of one control period comes from `dynamics.arc_motion`; future lidar points and the
goal are the current ones expressed in the predicted frame, o' = T_u⁻¹ o. Everything is batched
over robots (B) and candidates (K) and differentiable, so training backpropagates through it.
"""
from __future__ import annotations

import warnings

import numpy as np
import torch

from locus_runtime.controller import CandidateValues
from locus_runtime.dynamics import arc_motion


def inverse_transform(xy: torch.Tensor, motion: torch.Tensor) -> torch.Tensor:
    """Points (B, M, 2) seen from each predicted pose: motion (K, 3) → (B, K, M, 2)."""
    c, s = torch.cos(motion[:, 2]), torch.sin(motion[:, 2])
    d = xy[:, None, :, :] - motion[None, :, None, :2]
    x = c[None, :, None] * d[..., 0] + s[None, :, None] * d[..., 1]
    y = -s[None, :, None] * d[..., 0] + c[None, :, None] * d[..., 1]
    return torch.stack([x, y], -1)


def candidate_motions(grid: np.ndarray, dt: float) -> torch.Tensor:
    """SE(2) displacement (K, 3) of each candidate input held for one control period."""
    return arc_motion(torch.as_tensor(grid, dtype=torch.float32), dt)


def certificate_values(model, points: torch.Tensor, goal: torch.Tensor, motions: torch.Tensor):
    """h (B,), V (B,), h' (B, K), V' (B, K) for points (B, R, 2) and goal (B, 2), differentiably.

    The current scan is candidate 0 (identity motion), so one encoder call covers all K + 1.
    """
    motions = torch.cat([torch.zeros(1, 3, dtype=motions.dtype), motions])
    h_all = model.h_after(points, motions)
    v_all = model.V(inverse_transform(goal[:, None], motions)[:, :, 0])
    return h_all[:, 0], v_all[:, 0], h_all[:, 1:], v_all[:, 1:]


CHUNK = 32  # robots per encoder call: keeps the (chunk·R·K·48) activations in cache


class _Values(torch.nn.Module):
    def __init__(self, model, motions: torch.Tensor):
        super().__init__()
        self.model = model
        self.register_buffer("motions", motions)

    def forward(self, points, goal):
        return certificate_values(self.model, points, goal, self.motions)


class CandidateEvaluator:
    """`certificate_values` compiled for one model and one candidate set: what a control loop calls.

    The torch code is traced and frozen, which constant-folds the lookahead into the encoder's first
    layer and removes per-op Python overhead (≈ 2× faster for one robot). Same function, same
    numbers. It re-compiles by itself if the model's weights change (e.g. during training).
    """

    def __init__(self, model, motions: torch.Tensor):
        # Trained weights produce subnormal activations, which x86 computes several times slower
        # (measured 1.65 vs 0.85 ms a decision); flushing them to zero changes nothing measurable.
        # Process-wide, and set wherever the controller runs, so every caller gets the same numbers.
        torch.set_flush_denormal(True)
        self.model = model
        self.motions = motions
        self._params = list(model.parameters())  # walking the module tree each call costs ~40 µs
        self._fn = None
        self._version = None

    def _weights_version(self) -> tuple:
        return tuple(p._version for p in self._params)

    def __call__(self, points: np.ndarray, goal: np.ndarray) -> CandidateValues:
        p = torch.as_tensor(np.asarray(points), dtype=torch.float32)
        g = torch.as_tensor(np.asarray(goal), dtype=torch.float32)
        with torch.inference_mode():
            if self._fn is None or self._version != self._weights_version():
                self._version = self._weights_version()
                with warnings.catch_warnings():  # TorchScript is deprecated but is the compile-free option
                    warnings.simplefilter("ignore", DeprecationWarning)
                    traced = torch.jit.trace(_Values(self.model, self.motions).eval(), (p[:1], g[:1]), check_trace=False)
                    self._fn = torch.jit.freeze(traced)
            parts = [self._fn(p[i:i + CHUNK], g[i:i + CHUNK]) for i in range(0, len(p), CHUNK)]
        h, v, hn, vn = (torch.cat(x).numpy().astype(np.float64) for x in zip(*parts))
        return CandidateValues(h, v, hn, vn, np.linalg.norm(np.asarray(goal, dtype=np.float64), axis=-1))


def evaluate_candidates(model, points: np.ndarray, goal: np.ndarray, motions: torch.Tensor) -> CandidateValues:
    """One-off evaluation (eager torch, no compile step); loops should hold a `CandidateEvaluator`."""
    p = torch.as_tensor(np.asarray(points), dtype=torch.float32)
    g = torch.as_tensor(np.asarray(goal), dtype=torch.float32)
    with torch.inference_mode():
        h, v, hn, vn = (x.numpy().astype(np.float64) for x in certificate_values(model, p, g, motions))
    return CandidateValues(h, v, hn, vn, np.linalg.norm(np.asarray(goal, dtype=np.float64), axis=-1))
