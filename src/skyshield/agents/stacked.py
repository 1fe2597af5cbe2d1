"""Stacked networks and optimisers: ``P`` independent agents computed as one batch.

Every agent of a training run — one DDPG, or the five α members of an ensemble plus their
DDPG reference, over several seeds — is a *member* of a population. Member ``p``'s weights are
slice ``p`` of tensors shaped ``(P, in, out)``, and a forward pass is one batched matmul
(:func:`torch.baddbmm`) for all members. A single agent is the population ``P = 1``; there is
no second code path for it. The layer tensors are views of one ``(P, total)`` tensor per
network (:attr:`StackedMLP.flat`), which the optimisers, soft targets and averaging update in
one operation each instead of one per layer.

A float32 update computes its gradients with the compiled kernels of
:mod:`skyshield.agents.update_kernels`, one member at a time, on these same flat parameters.
The torch passes here are their reference, and serve acting, bfloat16 updates and the code
inside :func:`skyshield.mlp_kernels.disabled`.

The optimisers are elementwise (Adam; SGD with momentum, weight decay and Langevin noise), so
member ``p`` is updated as it would be alone; a per-member ``mask`` leaves members that must
not move (finished, or not their turn) untouched, state included. Each step is one compiled
pass per network (:mod:`skyshield.agents.optim_kernels`) computing every element by the same
scalar formula, so a member's arithmetic never depends on which other members are masked or
how many there are: members resumed from different moments continue bit for bit, and a
member of a population is updated exactly as it would be alone.
"""

from __future__ import annotations

import contextlib
import contextvars
import itertools
import math
from collections.abc import Iterator, Sequence

import numpy as np
import torch

from skyshield.agents import optim_kernels as kernels

Tensor = torch.Tensor
TensorList = list[Tensor] | tuple[Tensor, ...]

_HIDDEN_DTYPE: contextvars.ContextVar[torch.dtype | None] = contextvars.ContextVar(
    "hidden_dtype", default=None
)


@contextlib.contextmanager
def hidden_precision(dtype: torch.dtype | None) -> Iterator[None]:
    """Within the block, :class:`StackedMLP` computes its hidden-to-hidden layers (all but
    the first and the last) in ``dtype`` (e.g. ``torch.bfloat16``; None: float32).

    Mixed precision for training updates: the parameters stay float32 (each layer's weights
    are cast for its product, so their gradients come back float32), and so do the first
    layer (few inputs, little work), the output layer (Q values and actions keep float32
    resolution) and everything outside the networks.
    """
    token = _HIDDEN_DTYPE.set(dtype)
    try:
        yield
    finally:
        _HIDDEN_DTYPE.reset(token)


class StackedNetworks:
    """Forward passes of ``P`` stacked MLPs given as ``params`` ``[W0, b0, …]`` (see
    :class:`StackedMLP`, which owns its parameters; :meth:`StackedMLP.select` gives some of its
    members as one of these)."""

    def __init__(self, params: Sequence[Tensor], squash: bool) -> None:
        self.params = list(params)
        self.squash = squash

    def __call__(self, x: Tensor) -> Tensor:
        """``(P, N, in) → (P, N, out)``."""
        return forward(self.params, x, self.squash)


class StackedMLP(StackedNetworks):
    """``P`` MLPs of one shape: ``Linear → ReLU`` per hidden layer, then ``Linear`` (→ tanh).

    Args:
        params: ``[W0, b0, W1, b1, …]`` with ``W`` of shape ``(P, in, out)`` and ``b`` of
            shape ``(P, 1, out)``; copied into :attr:`flat`, whose views :attr:`params` are.
        squash: apply ``tanh`` to the output (actors).
    """

    def __init__(self, params: Sequence[Tensor], squash: bool) -> None:
        if len(params) % 2 or not params:
            raise ValueError("params must alternate weights and biases")
        p = params[0].shape[0]
        self.shapes = [tuple(t.shape[1:]) for t in params]
        #: Every parameter of member ``p`` in row ``p`` of one ``(P, total)`` tensor; ``params``
        #: are views of it, so an elementwise update (optimiser, soft target, averaging) is one
        #: operation on ``flat`` instead of one per layer.
        self.flat = torch.cat([t.detach().reshape(p, -1) for t in params], dim=1)
        super().__init__(split(self.flat, self.shapes), squash)

    @classmethod
    def init(
        cls,
        generators: Sequence[torch.Generator],
        in_dim: int,
        out_dim: int,
        hidden: Sequence[int],
        squash: bool,
        final_scale: float | None = None,
    ) -> StackedMLP:
        """Fresh weights, member ``p`` drawn from ``generators[p]`` only.

        Hidden layers use PyTorch's ``nn.Linear`` default, U(±1/√fan_in) for weights and
        biases; ``final_scale`` (e.g. 3e-3 for DDPG actors, Lillicrap et al.) narrows the last.
        """
        sizes = [in_dim, *hidden, out_dim]
        params: list[Tensor] = []
        for layer, (fan_in, fan_out) in enumerate(itertools.pairwise(sizes)):
            last = layer == len(sizes) - 2
            bound = final_scale if (last and final_scale is not None) else 1.0 / math.sqrt(fan_in)
            w, b = [], []
            for g in generators:
                w.append(torch.empty(fan_in, fan_out).uniform_(-bound, bound, generator=g))
                b.append(torch.empty(1, fan_out).uniform_(-bound, bound, generator=g))
            params += [torch.stack(w), torch.stack(b)]
        return cls(params, squash)

    @property
    def members(self) -> int:
        return self.params[0].shape[0]

    def select(self, members: Tensor | None) -> StackedNetworks:
        """The networks of ``members`` (``k`` member indices; all for None), computing
        ``(k, N, in) → (k, N, out)`` with gradients flowing back to their rows of
        :attr:`params`, so that work only some members need is done for them alone."""
        if members is None:
            return self
        return StackedNetworks([p[members] for p in self.params], self.squash)

    def clone(self) -> StackedMLP:
        """An independent detached copy (target networks, averaged copies)."""
        return StackedMLP([p.detach().clone() for p in self.params], self.squash)

    def requires_grad_(self, flag: bool = True) -> StackedMLP:
        """Make the layer views leaves of autograd (``flat`` itself never requires grad)."""
        for p in self.params:
            p.requires_grad_(flag)
        return self

    def flat_grad(self, grads: Sequence[Tensor]) -> Tensor:
        """Gradients with respect to :attr:`params` as one ``(P, total)`` tensor like ``flat``."""
        return torch.cat([g.reshape(g.shape[0], -1) for g in grads], dim=1)

    @torch.no_grad()
    def copy_(self, other: StackedMLP, mask: Tensor | None = None) -> None:
        """``self ← other`` for the members where ``mask`` (all if None)."""
        if mask is None:
            self.flat.copy_(other.flat)
        else:
            self.flat.copy_(torch.where(mask.view(-1, 1), other.flat, self.flat))

    @torch.no_grad()
    def lerp_(self, other: StackedMLP, weight: Tensor) -> None:
        """``self ← self + weight·(other − self)`` with a per-member weight ``(P,)``.

        Soft target updates (eq D13) and parameter averaging (eqs D11, D12); a member with
        weight 0 is left as it is.
        """
        if weight.shape[0] == 1:
            if float(weight[0]) != 0.0:
                self.flat.lerp_(other.flat, float(weight[0]))
            return
        self.flat.lerp_(other.flat, weight.view(-1, 1))


def forward(params: Sequence[Tensor], x: Tensor, squash: bool) -> Tensor:
    """The stacked MLP of ``params`` (``[W0, b0, …]``) on ``x``: ``Linear → ReLU`` per hidden
    layer, then ``Linear`` (→ tanh if ``squash``); see :func:`hidden_precision`."""
    last = len(params) // 2 - 1
    reduced = _HIDDEN_DTYPE.get()
    for layer in range(last + 1):
        w, b = params[2 * layer], params[2 * layer + 1]
        if reduced is not None and 0 < layer < last:
            x = torch.baddbmm(b.to(reduced), x.to(reduced), w.to(reduced))
        else:
            x = torch.baddbmm(b, x.float(), w)
        if layer < last:
            x = torch.relu(x)
    return torch.tanh(x) if squash else x


def split(flat: Tensor, shapes: Sequence[tuple[int, ...]]) -> list[Tensor]:
    """Views of the ``(P, total)`` tensor ``flat`` shaped ``(P, *shape)``, one per shape."""
    sizes = [math.prod(shape) for shape in shapes]
    chunks = flat.split(sizes, dim=1)
    return [c.view(flat.shape[0], *shape) for c, shape in zip(chunks, shapes, strict=True)]


def critic_forward(critic: StackedNetworks, obs: Tensor, action: Tensor) -> Tensor:
    """``Q(s, a)`` for stacked critics: ``(P, N, obs) × (P, N, act) → (P, N)``."""
    return critic(torch.cat([obs, action], dim=-1)).squeeze(-1)


#: The noise argument of a step without noise (never read: every ψ is 0 then).
_NO_NOISE = np.zeros((1, 1), dtype=np.float32)


def _array(t: Tensor) -> np.ndarray:
    """A contiguous float32 ``(P, …)`` tensor as a ``(P, n)`` NumPy view (the same memory:
    the kernels write it)."""
    if t.dtype != torch.float32 or not t.is_contiguous():
        raise ValueError("the optimiser kernels update contiguous float32 tensors")
    return t.detach().view(t.shape[0], -1).numpy()


def _input(t: Tensor) -> np.ndarray:
    """A kernel's read-only ``(P, n)`` input (gradients, noise) as a contiguous NumPy array:
    a view of a contiguous tensor, a copy of any other layout. A copy is the cheaper: on a
    column block of a wider tensor (rows further apart than their length) Numba's loops do
    not vectorise, and an SGLD step took 10–13× as long (227–248 against 17–24 µs per
    member of 14)."""
    t = t.detach().float()
    if not t.is_contiguous():
        t = t.contiguous()
    return t.view(t.shape[0], -1).numpy()


def _active(mask: Tensor | None, members: int) -> np.ndarray:
    return np.ones(members, dtype=np.bool_) if mask is None else mask.numpy().astype(np.bool_)


class StackedAdam:
    """Adam (Kingma and Ba) on stacked parameters with a per-member step count and mask."""

    def __init__(
        self, params: Sequence[Tensor], lr: float, betas=(0.9, 0.999), eps: float = 1e-8
    ) -> None:
        kernels.load()
        self.params = list(params)
        self.lr, self.betas, self.eps = lr, betas, eps
        self.exp_avg = [torch.zeros_like(p) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p) for p in self.params]
        self.steps = torch.zeros(self.params[0].shape[0], dtype=torch.float64)

    @torch.no_grad()
    def step(self, grads: TensorList, mask: Tensor | None = None) -> None:
        """One Adam step with ``grads`` for the members where ``mask`` (all if None)."""
        b1, b2 = self.betas
        self.steps += 1.0 if mask is None else mask.double()
        steps = self.steps.clamp(min=1.0).numpy()
        c1, c2 = 1.0 - b1**steps, np.sqrt(1.0 - b2**steps)
        active = _active(mask, self.steps.shape[0])
        for p, g, m, v in zip(self.params, grads, self.exp_avg, self.exp_avg_sq, strict=True):
            arrays = (_array(p), _input(g), _array(m), _array(v))
            kernels.adam_step(*arrays, active, self.lr, b1, b2, self.eps, c1, c2)

    def state_tensors(self) -> dict[str, Tensor]:
        state = {f"exp_avg.{i}": t for i, t in enumerate(self.exp_avg)}
        state.update({f"exp_avg_sq.{i}": t for i, t in enumerate(self.exp_avg_sq)})
        state["steps"] = self.steps
        return state


class LangevinSGD:
    """SGD with momentum and weight decay, plus the preconditioned SGLD noise of eq D4.

    For a loss gradient ``g`` (the agent minimises ``−J``, the adversary ``J``: eqs D9, D10):

    * ``moments`` (eq D4): ``μ_t = ρμ_{t−1} + (1−ρ)g``,
      ``C_t = ρC_{t−1} + (1−ρ)(g − μ_t)(g − μ_{t−1})`` (diagonal),
      ``ζ = μ_t + √C_t ⊙ ξ`` with ``ξ ~ N(0, I)``, direction ``d = g + ψζ``;
    * ``rmsprop`` (the public reference code): ``v = ρv + (1−ρ)g²``,
      ``d = g/(√v + 1e-8) + ψ·√(2/(η(√v + 1e-8)))·ξ``.

    Then ``buf = m·buf + d`` and ``θ ← θ − η·buf`` (PyTorch's SGD momentum). ``ψ`` is per
    member: ψ = 0 gives plain SGD (DDPG and the Tessler baselines); weight decay adds
    ``λθ`` to ``g`` first.
    """

    def __init__(
        self,
        params: Sequence[Tensor],
        lr: float,
        momentum: float,
        weight_decay: float,
        psi: Tensor,
        preconditioner: str = "moments",
        decay: float = 0.99,
    ) -> None:
        if preconditioner not in ("moments", "rmsprop"):
            raise ValueError(f"unknown preconditioner {preconditioner!r}")
        kernels.load()
        self.params = list(params)
        self.lr, self.momentum, self.weight_decay = lr, momentum, weight_decay
        self.psi = psi.float()
        self.noisy = bool((psi > 0).any())
        self.preconditioner, self.decay = preconditioner, decay
        self.buf = [torch.zeros_like(p) for p in self.params]
        self.mean = [torch.zeros_like(p) for p in self.params]
        self.var = [torch.zeros_like(p) for p in self.params]

    @torch.no_grad()
    def step(
        self, grads: Sequence[Tensor], noise: Sequence[Tensor] | None, mask: Tensor | None = None
    ) -> None:
        """One step; ``noise`` holds standard normal draws shaped like the parameters (one
        fused pass per network, :mod:`skyshield.agents.optim_kernels`)."""
        active = _active(mask, self.psi.shape[0])
        if not active.any():
            return
        noisy = noise is not None and self.noisy
        psi = self.psi.numpy() if noisy else np.zeros(self.psi.shape[0], dtype=np.float32)
        for i, (p, g) in enumerate(zip(self.params, grads, strict=True)):
            xi = _input(noise[i]) if noise is not None and noisy else _NO_NOISE
            args = (self.lr, self.momentum, self.weight_decay, self.decay)
            if self.preconditioner == "rmsprop":
                kernels.sgld_rmsprop_step(
                    _array(p), _input(g), _array(self.buf[i]), _array(self.var[i]), xi, psi,
                    active, *args,
                )  # fmt: skip
            else:
                kernels.sgld_moments_step(
                    _array(p), _input(g), _array(self.buf[i]), _array(self.mean[i]),
                    _array(self.var[i]), xi, psi, active, *args,
                )  # fmt: skip

    def state_tensors(self) -> dict[str, Tensor]:
        state = {f"buf.{i}": t for i, t in enumerate(self.buf)}
        state.update({f"mean.{i}": t for i, t in enumerate(self.mean)})
        state.update({f"var.{i}": t for i, t in enumerate(self.var)})
        return state
