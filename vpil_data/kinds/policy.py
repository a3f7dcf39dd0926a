"""The ``policy`` kind: a trained learner, its learning curve and its normalised evaluation."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass

import numpy as np

from vpil_data.envs.spec import EnvSpec
from vpil_data.errors import InputError
from vpil_data.formats.records import AIRL_REWARD_FORMAT, read_record
from vpil_data.formats.tables import read_table, rows
from vpil_data.kinds.annotation import Annotation
from vpil_data.kinds.base import Kind, Metrics
from vpil_data.rl.policy import ActorCritic

POLICY_FILE = "policy.pt"
EVALUATION_FILE = "evaluation.json"
CURVE_FILE = "curve.parquet"
TRAINING_EPISODES_FILE = "training_episodes.parquet"
CURVE_PLOT = "learning_curve.png"
REWARD_FILE = "reward.pt"  # the learned reward, for methods that keep one (AIRL's f)


def evaluation_seeds(seed: int, count: int) -> list[int]:
    """Env seeds of a policy's deterministic evaluation: one stream apart from training's."""
    return np.random.SeedSequence([seed, 0xE7A1]).generate_state(count).tolist()


@dataclass(frozen=True)
class Reference:
    """The two ends of the normalised return, per action mode: 0 is a uniform random policy,
    1 the pool's expert-tier policy run on the same seeds in the same mode."""

    random_return: float
    expert_deterministic: float
    expert_stochastic: float

    @classmethod
    def from_record(cls, record: dict) -> "Reference":
        """The reference as ``evaluation.json`` stores it. Policies trained before the per-mode
        reference stored one expert return, the pool's sampled expert-tier mean, and were
        normalised by it in both modes: read so, their normalised returns stay what they were."""
        if "expert_return" in record:
            return cls(record["random_return"], record["expert_return"], record["expert_return"])
        return cls(**record)

    def normalise(self, value: float, deterministic: bool) -> float:
        expert = self.expert_deterministic if deterministic else self.expert_stochastic
        return (value - self.random_return) / (expert - self.random_return)


@dataclass(frozen=True)
class PolicyMetrics(Metrics):
    """What the train stage records of a policy: its method, α, final evaluation and cost.

    Returns are with the mean action unless named stochastic; normalised ones put a uniform
    random policy at 0 and the pool's expert tier in the same action mode at 1. Fields with a
    default are absent from policies trained before they were recorded.
    """

    method: str
    final_return_mean: float
    final_return_std: float
    final_normalised_return: float
    env_steps: int
    wall_time_s: float
    objective: str | None = None
    alpha: float | None = None
    alpha_protocol: str | None = None
    alpha_interval: list[float] | None = None
    alpha_flags: list[str] = dataclasses.field(default_factory=list)
    final_stochastic_return_mean: float | None = None
    final_stochastic_return_std: float | None = None
    final_stochastic_normalised_return: float | None = None
    train_return_last100: float | None = None
    train_normalised_last100: float | None = None
    random_return: float | None = None
    expert_return_deterministic: float | None = None
    expert_return_stochastic: float | None = None
    discriminator_sampling: str | None = None
    seeds_together: list[int] | None = None
    members_together: int | None = None  # members of the learner it trained in (its seeds, or a sweep's row)


@dataclass(frozen=True)
class Policy(Kind[PolicyMetrics]):
    KIND = "policy"
    METRICS = PolicyMetrics

    @property
    def seed(self) -> int:
        return int(self.config["seed"])

    def annotation(self) -> Annotation:
        return self.input(Annotation)

    @property
    def env(self) -> EnvSpec:
        """The env of the pool the policy learned from."""
        return self.annotation().pool().env

    def load(self) -> ActorCritic:
        return ActorCritic.load(self.file(POLICY_FILE))

    def reward_record(self) -> dict:
        """The learned reward the policy was trained on (AIRL's f; :func:`vpil_data.imitation.airl.load_reward`).

        Raises:
            InputError: the artifact keeps none, or the file is not a readable record.
        """
        path = self.path / REWARD_FILE
        if not path.is_file():
            raise InputError(f"policy {self.ref} keeps no learned reward ({REWARD_FILE}): only airl policies do")
        return read_record(path, AIRL_REWARD_FORMAT, "reward record")

    def evaluation(self) -> dict:
        """The final evaluation record: seeds, reference, final returns."""
        return json.loads(self.file(EVALUATION_FILE).read_text())

    def curve(self) -> list[dict]:
        """The learning curve, one dict per evaluation (``step``, ``eval_return_mean``, ...)."""
        return rows(read_table(self.file(CURVE_FILE), "learning-curve"))

    def reference(self) -> Reference:
        return Reference.from_record(self.evaluation()["reference"])
