"""Network building blocks shared by the learners: seeded layers, the normalised-input MLP,
the keep-the-best-epoch fitting loop, and torch's thread count.

Seeding: nothing here (or in its callers) seeds torch's global generator. Each learner
makes its own ``torch.Generator`` from the seed it is given and draws its networks'
initial parameters from it, so building one learner neither depends on nor disturbs what
another, or the caller, draws. The layers draw exactly what ``nn.Linear``'s own
constructor draws, in the same order; since a fresh CPU ``torch.Generator().manual_seed(s)``
yields the same stream as ``torch.manual_seed(s)``, a seed gives the same parameters as it
did when the learners seeded the global generator.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Sequence

import numpy as np
import torch
from torch import nn

ACTIVATIONS: dict[str, type[nn.Module]] = {"tanh": nn.Tanh, "relu": nn.ReLU}
"""The hidden-layer activations a config may name."""


def use_threads(n: int) -> None:
    """Set torch's intra-op thread count for this process (the one place that does).

    Args:
        n: threads, at least 1.
    """
    torch.set_num_threads(n)


@contextlib.contextmanager
def threads(n: int) -> Iterator[None]:
    """Run a block with ``n`` intra-op threads of torch, then restore the count.

    Acting with a small network on a handful of observations is fastest on one thread: the
    others only spin, on the cores the env workers need (measured in ``vpil collect`` on
    HalfCheetah with two other jobs on the machine: 640 env steps/s with torch's default two
    threads, 4,600 with one).
    """
    before = torch.get_num_threads()
    use_threads(n)
    try:
        yield
    finally:
        use_threads(before)


def linear(in_features: int, out_features: int, generator: torch.Generator | None = None) -> nn.Linear:
    """An ``nn.Linear`` initialised as its constructor does, drawing from ``generator``.

    ``nn.Linear(a, b)`` draws from the global generator; this builds the layer without
    that draw and then makes the same two draws (Kaiming-uniform weight with a = √5,
    uniform bias in ±1/√fan_in) from ``generator``.

    Args:
        in_features, out_features: the layer's shape.
        generator: where the initial values come from; ``None`` is torch's global
            generator, as for torch's own init functions.
    """
    layer = nn.utils.skip_init(nn.Linear, in_features, out_features)
    # Mirrors nn.Linear.reset_parameters call for call, so the stream is consumed identically.
    nn.init.kaiming_uniform_(layer.weight, a=math.sqrt(5), generator=generator)
    bound = 1 / math.sqrt(in_features) if in_features > 0 else 0
    nn.init.uniform_(layer.bias, -bound, bound, generator=generator)
    return layer


def mlp(sizes: Sequence[int], activation: type[nn.Module], generator: torch.Generator | None = None,
        activate_last: bool = True) -> nn.Sequential:
    """Linear layers between consecutive ``sizes``, each followed by ``activation``.

    Args:
        sizes: widths from input to output, e.g. ``(obs_dim, 64, 64)``.
        activation: the activation module's class (``nn.Tanh``, ``nn.ReLU``).
        generator: where the initial parameters come from (:func:`linear`), layer by layer
            from the input side.
        activate_last: ``False`` leaves the last Linear without an activation (an output
            layer). Module indices are Linear, activation, Linear, ... either way, which is
            what saved state_dicts are keyed by.
    """
    layers: list[nn.Module] = []
    pairs = list(zip(sizes[:-1], sizes[1:]))
    for i, (a, b) in enumerate(pairs):
        layers.append(linear(a, b, generator))
        if activate_last or i < len(pairs) - 1:
            layers.append(activation())
    return nn.Sequential(*layers)


class NormalisedMLP(nn.Module):
    """x -> one logit: inputs standardised with stored statistics, then an MLP.

    The discriminator of the adversarial loop and the Γ+ vs Γ− classifier are this network.
    Its state_dict is ``mean``, ``std`` and ``body.N.weight`` / ``body.N.bias``, the keys
    that saved discriminator states (inside training checkpoints) carry.

    Args:
        in_dim: input width.
        hidden: hidden layer sizes (at least one).
        activation: activation class after every hidden layer.
        mean, std: per-input statistics; inputs become ``(x - mean) / std``.
        generator: where the initial parameters come from (``None``: torch's global one).
    """

    def __init__(self, in_dim: int, hidden: Sequence[int], activation: type[nn.Module], mean: np.ndarray,
                 std: np.ndarray, generator: torch.Generator | None = None) -> None:
        super().__init__()
        self.body = mlp((in_dim, *hidden, 1), activation, generator, activate_last=False)
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(n, in_dim) inputs -> (n,) logits."""
        return self.body((x - self.mean) / self.std).squeeze(-1)


class StackedNormalisedMLP(nn.Module):
    """K :class:`NormalisedMLP` members of one shape, stacked: (K, n, in_dim) -> (K, n) logits.

    Its state_dict is the members' own, keys unchanged, each value with a leading K dimension.
    """

    def __init__(self, members: Sequence[NormalisedMLP]) -> None:
        super().__init__()
        self.body = stack_mlp([m.body for m in members])
        self.register_buffer("mean", torch.stack([m.mean for m in members]))
        self.register_buffer("std", torch.stack([m.std for m in members]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body((x - self.mean[:, None]) / self.std[:, None]).squeeze(-1)


class StackedLinear(nn.Module):
    """K independent linear layers applied at once: ``y[k] = x[k] W[k]ᵀ + b[k]``.

    ``weight`` is (K, out, in) and ``bias`` (K, out), so member k's slice has the layout of
    an ``nn.Linear`` state_dict. Every op acts on each member's slice alone, and its result
    for member k does not depend on K (checked bit for bit in the tests): a learner trained
    among K others computes what it computes alone.
    """

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor) -> None:
        super().__init__()
        self.weight = nn.Parameter(weight)
        self.bias = nn.Parameter(bias)

    @classmethod
    def stack(cls, layers: Sequence[nn.Linear]) -> "StackedLinear":
        return cls(torch.stack([layer.weight.detach() for layer in layers]),
                   torch.stack([layer.bias.detach() for layer in layers]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(K, n, in) -> (K, n, out)."""
        if self.weight.shape[1] == 1:
            # torch computes a one-column batched matmul of batch size 1 another way (gemv)
            # than one of batch size K; the product written out is the same for every K
            return (x * self.weight).sum(-1, keepdim=True) + self.bias[:, None, :]
        return torch.baddbmm(self.bias[:, None, :], x, self.weight.transpose(1, 2))


def stack_mlp(members: Sequence[nn.Sequential]) -> nn.Sequential:
    """The K MLPs ``members`` (of one shape, from :func:`mlp`) as one stacked MLP.

    Module indices stay those of :func:`mlp`, so the stacked state_dict has the members'
    keys, each value with a leading member dimension.
    """
    return nn.Sequential(*(StackedLinear.stack([m[i] for m in members]) if isinstance(layer, nn.Linear) else layer
                           for i, layer in enumerate(members[0])))


def member_state(stacked: nn.Module, k: int) -> dict[str, torch.Tensor]:
    """Member ``k``'s state_dict from a stacked module whose every entry has a leading member
    dimension (copies, not views)."""
    return {key: value[k].detach().clone() for key, value in stacked.state_dict().items()}


def finite_members(stacked: nn.Module) -> torch.Tensor:
    """(K,) bool: which members' parameters are all finite."""
    return torch.stack([torch.isfinite(p.detach()).flatten(1).all(1) for p in stacked.parameters()]).all(0)


class Adam:
    """Adam (Kingma & Ba 2015, Algorithm 1) for stacked parameters, each member's gradient
    first clipped to its own global norm (as ``clip_grad_norm_`` does for one model).

    Every parameter has a leading member dimension K. The gradients of all parameters are
    gathered into one (K, P) buffer and the moments kept as (K, P) buffers, so a step is a
    dozen tensor ops whatever the number of parameters (torch's per-parameter kernels cost
    more than the arithmetic on small networks). Only ops that round once (products, sums,
    quotients, square roots; no fused multiply-add, lerp or addcmul, whose vectorised body
    and scalar tail round differently) touch the numbers, so a member's update does not
    depend on K. The state_dict has torch Adam's layout (``step``, ``exp_avg``,
    ``exp_avg_sq`` per parameter), so checkpoints of either load into the other.

    Args:
        params: the stacked parameters.
        lr: step size; ``param_groups[0]["lr"]`` may be changed between steps (schedules).
        betas, eps: Adam's.
        max_grad_norm: clip each member's gradient to this global norm first (``None``: no clip).
    """

    def __init__(self, params, lr: float, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8,
                 max_grad_norm: float | None = None) -> None:
        self.params = list(params)
        self.param_groups = [{"lr": lr, "betas": betas, "eps": eps, "params": list(range(len(self.params)))}]
        self.max_grad_norm = max_grad_norm
        members = self.params[0].shape[0]
        self._sizes = [p[0].numel() for p in self.params]
        self.exp_avg = torch.zeros(members, sum(self._sizes))
        self.exp_avg_sq = torch.zeros_like(self.exp_avg)
        self.steps = 0

    def zero_grad(self, set_to_none: bool = True) -> None:
        for p in self.params:
            p.grad = None

    def _per_parameter(self, flat: torch.Tensor) -> list[torch.Tensor]:
        """Views of a (K, P) buffer shaped as each parameter."""
        return [part.view(p.shape) for part, p in zip(torch.split(flat, self._sizes, dim=1), self.params)]

    @torch.no_grad()
    def step(self) -> None:
        group = self.param_groups[0]
        beta1, beta2 = group["betas"]
        members = self.exp_avg.shape[0]
        grad = torch.cat([p.grad.reshape(members, -1) for p in self.params], dim=1)
        if self.max_grad_norm is not None:
            coefficient = (self.max_grad_norm / (torch.linalg.vector_norm(grad, dim=1) + 1e-6)).clamp(max=1.0)
            grad.mul_(coefficient[:, None])
        self.steps += 1
        self.exp_avg.mul_(beta1).add_(grad * (1 - beta1))  # m ← β1 m + (1 − β1) g
        self.exp_avg_sq.mul_(beta2).add_(grad * grad * (1 - beta2))  # v ← β2 v + (1 − β2) g²
        # θ ← θ − lr / (1 − β1^t) · m / (√v / √(1 − β2^t) + ε)
        denominator = self.exp_avg_sq.sqrt().div_(math.sqrt(1 - beta2**self.steps)).add_(group["eps"])
        update = (self.exp_avg / denominator).mul_(group["lr"] / (1 - beta1**self.steps))
        for p, change in zip(self.params, self._per_parameter(update)):
            p.sub_(change)

    def state_dict(self) -> dict[str, Any]:
        if not self.steps:
            return {"state": {}, "param_groups": [dict(self.param_groups[0])]}
        step = torch.tensor(float(self.steps))
        return {"state": {i: {"step": step.clone(), "exp_avg": m.clone(), "exp_avg_sq": v.clone()}
                          for i, (m, v) in enumerate(zip(self._per_parameter(self.exp_avg),
                                                         self._per_parameter(self.exp_avg_sq)))},
                "param_groups": [dict(self.param_groups[0])]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        saved = state["param_groups"][0]
        self.param_groups[0].update({k: saved[k] for k in ("lr", "betas", "eps") if k in saved})
        self.param_groups[0]["betas"] = tuple(self.param_groups[0]["betas"])
        moments = state["state"]
        if not moments:
            self.steps = 0
            self.exp_avg.zero_(), self.exp_avg_sq.zero_()
            return
        members = self.exp_avg.shape[0]
        self.exp_avg.copy_(torch.cat([moments[i]["exp_avg"].reshape(members, -1) for i in range(len(self.params))], 1))
        self.exp_avg_sq.copy_(torch.cat([moments[i]["exp_avg_sq"].reshape(members, -1)
                                         for i in range(len(self.params))], 1))
        self.steps = int(float(moments[0]["step"]))


def member_optimiser_state(optimiser: torch.optim.Optimizer, k: int) -> dict[str, Any]:
    """Member ``k``'s slice of a stacked model's optimiser state_dict (its moments; the shared step)."""
    full = optimiser.state_dict()
    return {"state": {i: {name: value if name == "step" else value[k].clone() for name, value in moments.items()}
                      for i, moments in full["state"].items()},
            "param_groups": full["param_groups"]}


def stack_optimiser_states(states: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The members' optimiser state_dicts (:func:`member_optimiser_state`) as one of the stacked model."""
    moments = [s["state"] for s in states]
    return {"param_groups": states[0]["param_groups"],
            "state": {i: {name: moments[0][i][name] if name == "step" else torch.stack([m[i][name] for m in moments])
                          for name in moments[0][i]} for i in moments[0]}}


@dataclass(frozen=True)
class Fit:
    """What :func:`fit_keeping_best` did.

    Attributes:
        epochs: epochs run (fewer than asked when patience ran out).
        train_loss: mean minibatch loss of the last epoch run (NaN with no training rows).
        best_loss: the best held-out loss, the one of the parameters kept (``inf`` if
            none was finite).
        best_epoch: the epoch (from 1) whose parameters were kept; 0 if none was.
    """

    epochs: int
    train_loss: float
    best_loss: float
    best_epoch: int


def fit_keeping_best(
    model: nn.Module,
    optimiser: torch.optim.Optimizer,
    batch_loss: Callable[[np.ndarray], torch.Tensor],
    held_out_loss: Callable[[], torch.Tensor],
    n_train: int,
    batch_size: int,
    max_epochs: int,
    rng: np.random.Generator,
    patience: int | None = None,
    min_improvement: float = 0.0,
    scheduler: torch.optim.lr_scheduler.LRScheduler | None = None,
) -> Fit:
    """Epochs of minibatch steps, keeping the parameters of the epoch with the best held-out loss.

    Every epoch draws one permutation of the ``n_train`` training rows from ``rng`` and
    steps ``optimiser`` on consecutive ``batch_size`` slices of it; then the held-out loss
    is evaluated (without gradients). An epoch counts as better when its held-out loss is
    below the best so far minus ``min_improvement``; ``patience`` such misses in a row stop
    the loop. At the end ``model`` holds the best epoch's state (all of its state_dict).

    Args:
        model: the network whose state is kept and restored.
        optimiser: steps the parameters ``batch_loss`` depends on.
        batch_loss: loss of the training rows with these positions (0 .. n_train - 1).
        held_out_loss: loss on the held-out rows.
        n_train: number of training rows.
        batch_size: rows per minibatch (the last one may be smaller).
        max_epochs: upper bound on epochs.
        rng: draws each epoch's permutation.
        patience: stop after this many epochs in a row without a better held-out loss;
            ``None`` runs every epoch.
        min_improvement: how much lower than the best a held-out loss must be to count.
        scheduler: stepped after every optimiser step, if given.

    Returns:
        :class:`Fit`.
    """
    best, best_state, best_epoch, stale = float("inf"), None, 0, 0
    epoch, train_loss = 0, float("nan")
    for epoch in range(1, max_epochs + 1):
        model.train()
        order = rng.permutation(n_train)
        losses = []
        for begin in range(0, n_train, batch_size):
            loss = batch_loss(order[begin:begin + batch_size])
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            if scheduler is not None:
                scheduler.step()
            losses.append(float(loss.detach()))
        train_loss = float(np.mean(losses)) if losses else float("nan")
        with torch.no_grad():
            held_out = float(held_out_loss())
        if held_out < best - min_improvement:  # a NaN loss never counts as better
            best, best_epoch, stale = held_out, epoch, 0
            best_state = {k: v.clone() for k, v in model.state_dict().items()}
        else:
            stale += 1
            if patience is not None and stale >= patience:
                break
    if best_state is not None:
        model.load_state_dict(best_state)
    return Fit(epoch, train_loss, best, best_epoch)
