"""What every RL learner's ``train`` function takes and returns (PPO's and ARS's)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from vpil_data.rl.policy import Actor

ProgressFn = Callable[[int, dict[str, float]], None]
"""``progress(env_steps, stats)``, called as training goes."""
CheckpointFn = Callable[[int, Actor], None]
"""``on_checkpoint(env_steps, policy)`` with the live policy: copy what you need."""
SeedCheckpointFn = Callable[[int, int, Actor], None]
"""``on_checkpoint(seed_index, env_steps, policy)``: a :data:`CheckpointFn` of several seeds trained together."""


@dataclass
class TrainResult:
    policy: Actor
    episodes: list[tuple[int, float, int]]  # (env step at the episode's end, env return, length)
    env_steps: int
    wall_time_s: float

    @property
    def steps_per_second(self) -> float:
        return self.env_steps / self.wall_time_s
