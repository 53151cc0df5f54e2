"""The motor bridge's CBF check of a command against the certificate of the scan it claims to derive from.

The certificate evaluator publishes, per scan, h and h′ for every candidate of the controller's grid;
the supervisor picks one candidate and publishes it. This module decides, independently of the
supervisor, whether a command (v, ω) is one the certificate allows:

- Which candidate: the nearest grid point in (v / v_scale, ω / ω_scale), and only if it lies within
  `match_tol` of it (full-scale units). No interpolation: h′ is a nonlinear function of the input that
  the evaluator only computed at the grid points, so an off-grid command has no certified h′ and is
  rejected rather than credited with a guess.
- Allowed: that candidate satisfies the CBF condition h′ ≤ (1 − α_h)·h, or, when no candidate does,
  it is (within `least_tol`) the least-violating one — what the controller falls back to.
- Zero is always allowed: stopping is what every override falls back to.

Pure functions, no I/O: the bridge keeps the certificates and turns a rejection into zero and a fault.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

ACCEPT_ZERO = "zero"
ACCEPT_CBF = "cbf"
ACCEPT_LEAST = "least_violating"


@dataclass(frozen=True)
class Certificate:
    """What the check needs of a CertificateState: h, the candidate grid (K, 2) and h′ per candidate."""

    h: float
    grid: np.ndarray
    h_next: np.ndarray

    @classmethod
    def from_msg(cls, msg) -> "Certificate":
        """Validated from a locus_msgs/CertificateState (ValueError naming the problem otherwise)."""
        grid = np.stack([np.asarray(msg.candidate_v, dtype=np.float64),
                         np.asarray(msg.candidate_omega, dtype=np.float64)], -1)
        h_next = np.asarray(msg.h_next, dtype=np.float64)
        if len(grid) == 0 or h_next.shape != (len(grid),):
            raise ValueError(f"certificate: {len(grid)} candidates, {h_next.size} h_next values")
        if not (math.isfinite(msg.h) and np.isfinite(grid).all() and np.isfinite(h_next).all()):
            raise ValueError("certificate: non-finite value")
        return cls(float(msg.h), grid, h_next)


@dataclass(frozen=True)
class Verdict:
    accepted: bool
    reason: str  # ACCEPT_* when accepted, else why not
    index: int = -1  # the candidate the command was matched to (-1: none)
    violation: float = math.nan  # h′ − (1 − α_h)·h of that candidate


def check_command(u: tuple[float, float], cert: Certificate, alpha_h: float, scale: tuple[float, float],
                  match_tol: float = 1e-3, least_tol: float = 1e-3) -> Verdict:
    """Whether command `u` = (v, ω) is allowed by `cert` (see the module docstring).

    `scale` = (v_scale, ω_scale) > 0 makes the matching distance unit-free (e.g. the profile's limits)."""
    v, w = u
    if v == 0.0 and w == 0.0:
        return Verdict(True, ACCEPT_ZERO)
    dist = np.hypot((cert.grid[:, 0] - v) / scale[0], (cert.grid[:, 1] - w) / scale[1])
    index = int(dist.argmin())
    if dist[index] > match_tol:
        return Verdict(False, f"({v:.3f}, {w:.3f}) is no candidate of the certificate's grid")
    violation = cert.h_next - (1.0 - alpha_h) * cert.h
    mine = float(violation[index])
    if mine <= 0:
        return Verdict(True, ACCEPT_CBF, index, mine)
    least = float(violation.min())
    if least > 0 and mine <= least + least_tol:
        return Verdict(True, ACCEPT_LEAST, index, mine)
    why = "violates the CBF condition" if least <= 0 else "is not the least-violating candidate"
    return Verdict(False, f"candidate {index} {why}: h' - (1 - alpha_h) h = {mine:.4f} (least {least:.4f})",
                   index, mine)
