"""Stacked networks and optimisers: ``P`` independent agents computed as one batch.

Every agent of a training run — one DDPG, or the five α members of an ensemble plus their
DDPG reference, over several seeds — is a *member* of a population. Member ``p``'s weights are
slice ``p`` of tensors shaped ``(P, in, out)``, and a forward pass is one batched matmul
(:func:`torch.baddbmm`) for all members. A single agent is the population ``P = 1``; there is
no second code path. The layer tensors are views of one ``(P, total)`` tensor per network
(:attr:`StackedMLP.flat`), which the optimisers, soft targets and averaging update in one
operation each instead of one per layer.

The optimisers are elementwise (Adam; SGD with momentum, weight decay and Langevin noise), so
member ``p`` is updated as it would be alone; a per-member ``mask`` leaves members that must
not move (finished, or not their turn) untouched, state included. A population (``P > 1``)
always takes the per-member path, even when every member is in step, so a member's arithmetic
never depends on which other members are masked: members resumed from different moments
continue bit for bit. The fused multi-tensor fast path is for a single agent (``P = 1``); it
differs from the per-member path by float rounding only.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import cast

import torch

Tensor = torch.Tensor
TensorList = list[Tensor] | tuple[Tensor, ...]  # what the fused torch._foreach_* ops take


class StackedMLP:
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
        self.params = split(self.flat, self.shapes)
        self.squash = squash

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

    def __call__(self, x: Tensor) -> Tensor:
        """``(P, N, in) → (P, N, out)``."""
        last = len(self.params) // 2 - 1
        for layer in range(last + 1):
            x = torch.baddbmm(self.params[2 * layer + 1], x, self.params[2 * layer])
            if layer < last:
                x = torch.relu(x)
        return torch.tanh(x) if self.squash else x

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


def split(flat: Tensor, shapes: Sequence[tuple[int, ...]]) -> list[Tensor]:
    """Views of the ``(P, total)`` tensor ``flat`` shaped ``(P, *shape)``, one per shape."""
    sizes = [math.prod(shape) for shape in shapes]
    chunks = flat.split(sizes, dim=1)
    return [c.view(flat.shape[0], *shape) for c, shape in zip(chunks, shapes, strict=True)]


def critic_forward(critic: StackedMLP, obs: Tensor, action: Tensor) -> Tensor:
    """``Q(s, a)`` for stacked critics: ``(P, N, obs) × (P, N, act) → (P, N)``."""
    return critic(torch.cat([obs, action], dim=-1)).squeeze(-1)


def _per_member(values: Tensor, like: Tensor) -> Tensor:
    """A ``(P,)`` vector shaped to broadcast over the members of ``like`` (``(P, …)``)."""
    return values.view(-1, *([1] * (like.dim() - 1)))


class _HeldRows:
    """The rows of ``tensors`` outside ``mask`` (members that must not move), saved before an
    in-place step over every row and put back after it: each member's arithmetic is the same
    kernels on the same full tensors whichever members are masked, and a masked member is left
    exactly as it was (its state included). Cheaper than computing every update out of place
    and selecting by the mask, since only the held rows are copied."""

    def __init__(self, mask: Tensor | None, tensors: Sequence[Tensor]) -> None:
        self.rows = None if mask is None else torch.nonzero(~mask).flatten()
        self.saved = [] if self.rows is None else [(t, t[self.rows]) for t in tensors]

    def restore(self) -> None:
        for tensor, rows in self.saved:
            tensor[self.rows] = rows


class StackedAdam:
    """Adam (Kingma and Ba) on stacked parameters with a per-member step count and mask."""

    def __init__(
        self, params: Sequence[Tensor], lr: float, betas=(0.9, 0.999), eps: float = 1e-8
    ) -> None:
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
        if self.steps.shape[0] == 1 and (mask is None or bool(mask.all())):
            # Fast path (a single agent): fused multi-tensor ops, scalar corrections.
            t = float(self.steps[0])
            c1, c2 = 1.0 - b1**t, math.sqrt(1.0 - b2**t)
            torch._foreach_lerp_(self.exp_avg, grads, 1.0 - b1)
            torch._foreach_mul_(self.exp_avg_sq, b2)
            torch._foreach_addcmul_(self.exp_avg_sq, grads, grads, 1.0 - b2)
            denom = torch._foreach_sqrt(self.exp_avg_sq)
            torch._foreach_div_(denom, c2)
            torch._foreach_add_(denom, self.eps)
            torch._foreach_addcdiv_(self.params, self.exp_avg, denom, -self.lr / c1)
            return
        steps = self.steps.clamp(min=1.0)
        c1_members = (1.0 - b1**steps).float()
        c2_members = (1.0 - b2**steps).float().sqrt()
        held = _HeldRows(mask, [*self.params, *self.exp_avg, *self.exp_avg_sq])
        for p, g, m, v in zip(self.params, grads, self.exp_avg, self.exp_avg_sq, strict=True):
            c1_p, c2_p = _per_member(c1_members, p), _per_member(c2_members, p)
            m.lerp_(g, 1.0 - b1)
            v.lerp_(g * g, 1.0 - b2)
            p.add_((m / c1_p) / (v.sqrt() / c2_p + self.eps), alpha=-self.lr)
        held.restore()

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
        self.params = list(params)
        self.lr, self.momentum, self.weight_decay = lr, momentum, weight_decay
        self.psi = psi.float()
        self.noisy = bool((psi > 0).any())
        self.uniform_psi = float(psi[0]) if bool((psi == psi[0]).all()) else None
        self.preconditioner, self.decay = preconditioner, decay
        self.buf = [torch.zeros_like(p) for p in self.params]
        self.mean = [torch.zeros_like(p) for p in self.params]
        self.var = [torch.zeros_like(p) for p in self.params]

    @torch.no_grad()
    def step(
        self, grads: Sequence[Tensor], noise: Sequence[Tensor] | None, mask: Tensor | None = None
    ) -> None:
        """One step; ``noise`` holds standard normal draws shaped like the parameters."""
        rho = self.decay
        precondition = self.preconditioner == "rmsprop"
        if mask is not None and bool(mask.all()):
            mask = None
        noisy = noise is not None and self.noisy
        if mask is None and not precondition and self.params[0].shape[0] == 1:
            self._fast_step(list(grads), noise if noisy else None)
            return
        if mask is not None and not bool(mask.any()):
            return
        draws = cast(Sequence[Tensor], noise)  # indexed only where noisy (noise is not None)
        # Each line is a handful of fused elementwise operations on the (P, total) tensors
        # (torch.add with alpha, addcmul), in place on every member; the masked members'
        # rows are put back afterwards (_HeldRows).
        held = _HeldRows(mask, [*self.params, *self.buf, *self.mean, *self.var])
        for i, (p, g) in enumerate(zip(self.params, grads, strict=True)):
            if self.weight_decay:
                g = torch.add(g, p, alpha=self.weight_decay)
            if precondition:
                var = self.var[i].lerp_(g * g, 1.0 - rho)
                scale = 1.0 / (var.sqrt() + 1e-8)
                d = g * scale
                if noisy:
                    d = d + _per_member(self.psi, p) * (2.0 * scale / self.lr).sqrt() * draws[i]
            else:
                d = g
                if noisy:
                    diff_old = g - self.mean[i]  # g − μ_{t−1}
                    mean = self.mean[i].lerp_(g, 1.0 - rho)  # μ_t
                    var = self.var[i].mul_(rho).addcmul_(g - mean, diff_old, value=1.0 - rho)
                    zeta = torch.addcmul(mean, var.clamp(min=0.0).sqrt_(), draws[i])
                    d = torch.addcmul(g, _per_member(self.psi, p), zeta)
            buf = self.buf[i].mul_(self.momentum).add_(d) if self.momentum else d
            p.add_(buf, alpha=-self.lr)
        held.restore()

    def _fast_step(self, grads: TensorList, noise: Sequence[Tensor] | None) -> None:
        """The unmasked ``moments`` step with fused multi-tensor ops (same arithmetic)."""
        rho = self.decay
        if self.weight_decay:
            grads = torch._foreach_add(grads, self.params, alpha=self.weight_decay)
        d = grads
        if noise is not None:
            diff_old = torch._foreach_sub(grads, self.mean)  # g − μ_{t−1}
            torch._foreach_lerp_(self.mean, grads, 1.0 - rho)  # μ_t
            diff_new = torch._foreach_sub(grads, self.mean)  # g − μ_t
            torch._foreach_mul_(self.var, rho)
            torch._foreach_addcmul_(self.var, diff_new, diff_old, value=1.0 - rho)  # C_t
            zeta: TensorList = torch._foreach_clamp_min(self.var, 0.0)
            torch._foreach_sqrt_(zeta)
            torch._foreach_mul_(zeta, list(noise))
            torch._foreach_add_(zeta, self.mean)  # ζ ~ N(μ_t, C_t)
            if self.uniform_psi is not None:
                torch._foreach_mul_(zeta, self.uniform_psi)
            else:
                zeta = [_per_member(self.psi, z) * z for z in zeta]
            d = torch._foreach_add(grads, zeta)
        if self.momentum:
            torch._foreach_mul_(self.buf, self.momentum)
            torch._foreach_add_(self.buf, d)
            d = self.buf
        torch._foreach_add_(self.params, d, alpha=-self.lr)

    def state_tensors(self) -> dict[str, Tensor]:
        state = {f"buf.{i}": t for i, t in enumerate(self.buf)}
        state.update({f"mean.{i}": t for i, t in enumerate(self.mean)})
        state.update({f"var.{i}": t for i, t in enumerate(self.var)})
        return state
