"""Baseline controllers for the comparative benchmark, behind the same `Policy` interface as LOCUS."""
from __future__ import annotations

from locus_runtime.config import ConfigError
from locus_runtime.profiles import RobotProfile

NAMES = ("mpc", "ppo", "state_cbf", "dwa")


def make(name: str, profile: RobotProfile, checkpoint=None):
    """Baseline policy by name; `checkpoint` overrides the shipped model of learned baselines."""
    if name == "mpc":
        from locus_runtime.baselines.mpc import MPCPolicy  # noqa: PLC0415 - cvxpy

        return MPCPolicy(profile)
    if name == "dwa":
        from locus_runtime.baselines.dwa import DWAPolicy  # noqa: PLC0415

        return DWAPolicy(profile)
    if name == "ppo":
        from locus_runtime.baselines.ppo import PPOPolicy  # noqa: PLC0415 - stable-baselines3

        return PPOPolicy(profile, checkpoint)
    if name == "state_cbf":
        from locus_runtime.baselines.state_cbf import StateCBFPolicy  # noqa: PLC0415

        return StateCBFPolicy(profile, checkpoint)
    raise ConfigError(f"unknown controller {name!r} (have: locus, {', '.join(NAMES)})")
