"""What a policy is: observation batch -> trajectories, with a reset between batches of episodes."""
from __future__ import annotations

from typing import Any, Protocol, runtime_checkable


@runtime_checkable
class Policy(Protocol):
    """Maps an observation batch to trajectories (B, N, 3): egocentric x, y metres (x forward,
    y left) and yaw radians (CCW) of N waypoints."""

    def reset(self, batch_size: int) -> None:
        """Start of a batch of episodes (clear any history)."""

    def __call__(self, observation: Any) -> Any:
        """observation: fields of ``policy.transforms.OBSERVATION_KEYS`` with a leading batch axis B."""


@runtime_checkable
class PrivilegedPolicy(Policy, Protocol):
    """A policy that also reads the simulator's batch of episode params (the expert)."""

    def bind(self, params: Any) -> None:
        """Called with the batched ``sim.env.EnvParams`` before each batch."""
