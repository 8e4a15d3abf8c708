"""The room protocol every agent of the visual-room experiments follows: explore without
reward, then per reward place a random walk that learns the value and an exploitation
phase whose reward per step is reported (after a burn-in)."""

from __future__ import annotations

from dataclasses import dataclass

from .cli import checked


@dataclass
class RoomProtocol:
    """The protocol's configuration fields, shared by the experiments' configs."""

    seed: int = checked(0, ge=0)
    """Seeds everything random in a run: the room's noise and teleports, the random
    actions and the learners' initialisation."""
    noise: float = checked(0.05, ge=0)
    """Standard deviation of the Gaussian pixel noise."""
    explore_steps: int = checked(40_000, ge=1)
    """Random-walk steps without reward (the features, or the auto-encoder, learn)."""
    value_steps: int = checked(3_000, ge=1)
    """Random-walk steps per place after the reward appears (the value learns)."""
    exploit_steps: int = checked(5_000, ge=0)
    """Greedy steps per place (the learners keep learning)."""
    burn_in: int = checked(1_000, ge=0, le="exploit_steps")
    """First exploitation steps left out of the reported reward per step (the value is
    still settling there; ``reward_per_step_exploit_all`` averages over every step)."""
