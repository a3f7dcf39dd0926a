"""The Γ+ vs Γ− classifier of Algorithm 1 (paper, section 4.2): f_ψ(s, a) -> [0, 1].

The paper's network, 1000-1000-100-50 ReLU with a sigmoid output, on concat(s, a)
standardised with statistics of the training data. Trained with Adam and early stopping
on a validation split by default. Two SGD recipes at the paper's initial step size 5e-4:
``sgd-reference`` is the reference code's plain SGD (its decay never fires), far slower
to converge; ``sgd-paper`` is what the paper prints (section 6, "Implementation of α
estimation"): the step size decayed by ×0.99 after every optimiser step. Every optimizer
keeps the validation early stopping, a guard the paper does not mention.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from vpil_data.errors import InputError
from vpil_data.nn import NormalisedMLP, fit_keeping_best, use_threads

OPTIMIZERS = ("adam", "sgd-reference", "sgd-paper")
SGD_LEARNING_RATE = 5e-4
"""The initial step size of both SGD recipes (paper and reference code)."""
PAPER_DECAY_PER_STEP = 0.99
"""``sgd-paper``: the step size is multiplied by this after every optimiser step."""


@dataclass(frozen=True)
class ClassifierConfig:
    """Settings of the Γ+ vs Γ− classifier.

    Attributes:
        hidden: hidden layer sizes (the paper's 1000-1000-100-50).
        optimizer: ``adam``, ``sgd-reference`` or ``sgd-paper`` (module docstring).
        learning_rate: Adam's step size (both SGD recipes start at :data:`SGD_LEARNING_RATE`).
        batch_size: minibatch size.
        max_epochs: upper bound on passes over the training data.
        patience: stop after this many epochs without a better validation loss.
        max_train_per_side: transitions per side used for training in one iteration (a
            random subset): the 1000-wide layers cost about 6 MFLOP per sample, so this
            bounds an iteration's time on a CPU.
        threads: torch intra-op threads while training.
    """

    hidden: tuple[int, ...] = (1000, 1000, 100, 50)
    optimizer: str = field(default="adam", metadata={"choices": OPTIMIZERS})
    learning_rate: float = 1e-3
    batch_size: int = 512
    max_epochs: int = 15
    patience: int = 2
    max_train_per_side: int = 5_000
    threads: int = 2

    def validate(self) -> None:
        if self.optimizer not in OPTIMIZERS:
            raise InputError(f"unknown classifier optimizer {self.optimizer!r}: use {', '.join(OPTIMIZERS)}")
        if not self.hidden or min(self.hidden) < 1 or self.batch_size < 1 or self.max_epochs < 1:
            raise InputError("classifier needs positive layer sizes, batch size and epochs")


class Classifier(NormalisedMLP):
    """f(s, a) = P(Γ+ | s, a): the shared :class:`~vpil_data.nn.NormalisedMLP` with ReLU layers.

    Args:
        in_dim: width of the concatenated (s, a).
        hidden: hidden layer sizes.
        mean, std: input statistics of the training data.
        generator: where the initial parameters come from (``None``: torch's global one).
    """

    def __init__(self, in_dim: int, hidden: tuple[int, ...], mean: np.ndarray, std: np.ndarray,
                 generator: torch.Generator | None = None) -> None:
        super().__init__(in_dim, hidden, nn.ReLU, mean, std, generator)

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        """(n, in_dim) inputs -> (n,) logits of Γ+."""
        return self(x)

    @torch.no_grad()
    def score(self, x: np.ndarray, batch: int = 8192) -> np.ndarray:
        """P(Γ+ | s, a) for every row of ``x``."""
        out = [torch.sigmoid(self.logits(torch.as_tensor(x[i:i + batch], dtype=torch.float32))).numpy()
               for i in range(0, len(x), batch)]
        return np.concatenate(out).astype(np.float64) if out else np.zeros(0)


@dataclass
class TrainReport:
    epochs: int
    train_loss: float
    validation_loss: float
    validation_accuracy: float


def train_classifier(positive: np.ndarray, negative: np.ndarray, config: ClassifierConfig,
                     rng: np.random.Generator) -> tuple[Classifier, TrainReport]:
    """Fit f(x) = P(positive | x) on two samples; a tenth of each is kept for early stopping.

    All randomness comes from ``rng``: its first draw seeds a private torch generator for
    the initial parameters; torch's global generator is neither seeded nor drawn.
    """
    config.validate()
    use_threads(config.threads)
    generator = torch.Generator().manual_seed(int(rng.integers(2**31)))
    take = lambda x: x[rng.permutation(len(x))[: config.max_train_per_side]]  # noqa: E731
    positive, negative = take(positive), take(negative)
    x = np.concatenate([positive, negative]).astype(np.float32)
    y = np.concatenate([np.ones(len(positive)), np.zeros(len(negative))]).astype(np.float32)
    order = rng.permutation(len(x))
    n_val = max(1, len(x) // 10)
    val, train = order[:n_val], order[n_val:]
    mean, std = x[train].mean(0), x[train].std(0) + 1e-6
    model = Classifier(x.shape[1], config.hidden, mean, std, generator)
    # Balanced loss: Γ+ and Γ− may differ in size after selection; weight each side equally.
    pos_weight = torch.tensor(max(1.0, (y[train] == 0).sum()) / max(1.0, (y[train] == 1).sum()))
    loss_fn = nn.BCEWithLogitsLoss(pos_weight=pos_weight)
    if config.optimizer == "adam":
        optimiser = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
    else:
        optimiser = torch.optim.SGD(model.parameters(), lr=SGD_LEARNING_RATE)
    # sgd-paper: "an exponential decay rate of 0.99 at each step"; the others keep their rate
    decay = (torch.optim.lr_scheduler.ExponentialLR(optimiser, PAPER_DECAY_PER_STEP)
             if config.optimizer == "sgd-paper" else None)
    x_train, y_train = torch.as_tensor(x[train]), torch.as_tensor(y[train])
    x_val, y_val = torch.as_tensor(x[val]), torch.as_tensor(y[val])
    # Early stopping: an epoch must lower the validation loss by 1e-4 to count as better.
    fit = fit_keeping_best(model, optimiser, lambda batch: loss_fn(model.logits(x_train[batch]), y_train[batch]),
                           lambda: loss_fn(model.logits(x_val), y_val), len(train), config.batch_size,
                           config.max_epochs, rng, patience=config.patience, min_improvement=1e-4, scheduler=decay)
    with torch.no_grad():
        accuracy = float(((model.logits(x_val) > 0).float() == y_val).float().mean())
    return model, TrainReport(fit.epochs, fit.train_loss, fit.best_loss, accuracy)
