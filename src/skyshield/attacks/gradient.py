"""White-box observation attacks, batched over states: Frank–Wolfe, PGD, FGSM; and random noise.

All of them work on the target's normalised observation ``z`` and perturbation ``δ`` with
``‖δ‖∞ ≤ ε``, and push the target's actor loss up, i.e. lower

    Q(z, μ(z + δ))            (the true state in the critic; docs/agents.md)

The gradient ``g = ∇_δ L_π = −∇_δ Q(z, μ(z + δ))`` is the same for every attack.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from skyshield import mlp_kernels
from skyshield.attacks.base import ObservationAttack, normalised_delta_to_raw
from skyshield.errors import ConfigError
from skyshield.networks import mlp_layers, stack_layers
from skyshield.policies import Differentiable


def actor_loss_gradient(
    target: Differentiable, z: torch.Tensor, delta: torch.Tensor
) -> torch.Tensor:
    """``∇_δ [−Q(z, μ(z + δ))]`` for a batch (see :func:`gradient_function`)."""
    return gradient_function(target, z)(delta)


def gradient_function(
    target: Differentiable, z: torch.Tensor
) -> Callable[[torch.Tensor], torch.Tensor]:
    """``δ ↦ ∇_δ [−Q(z, μ(z + δ))]`` for fixed states ``z``: what does not depend on δ (the
    layers, both first layers on z, the padded layout of a :class:`PerRowTargets`) is
    computed once for all of an attack's iterations.

    SkyShield's own actor/critic MLPs get a hand-written backward pass, a chain of a few
    matmuls and ReLU backwards that skips the autograd engine, equal to autograd within float
    rounding (tested). Where :func:`skyshield.mlp_kernels.applies` (torch on one thread, or a
    small batch), the chain is one compiled call per gradient, each row through its target;
    otherwise it is torch's: one target is a stack of one, and the rows of a
    :class:`PerRowTargets` (each through its own target) go in one padded batched pass over
    the targets present. Any other target goes through autograd, target by target.
    """
    from skyshield.attacks.base import PerRowTargets

    if isinstance(target, PerRowTargets):
        return _per_row_function(target, z)
    actor, critic = _stack_of_one(target.actor), _stack_of_one(target.critic)
    if actor is None or critic is None:
        return lambda delta: _autograd_gradient(target, z, delta)
    if mlp_kernels.applies(len(z)):
        return _CompiledGradient(actor[1], critic[1], z, mlp_kernels.one_group(len(z)))
    gradient = _stacked_gradient(actor[0], critic[0], z[None])
    return lambda delta: gradient(delta[None])[0]


class _CompiledGradient:
    """The gradient function as one :mod:`skyshield.mlp_kernels` call per gradient; a whole
    attack's iterations as one call (:func:`sign_gradient_steps`)."""

    def __init__(self, actor, critic, z: torch.Tensor, grouped: mlp_kernels.Groups) -> None:
        self.actor, self.critic, self.grouped = actor, critic, grouped
        self.states = z.detach().numpy()

    def __call__(self, delta: torch.Tensor) -> torch.Tensor:
        return torch.from_numpy(
            mlp_kernels.actor_loss_gradient(
                self.actor, self.critic, self.states, delta.detach().numpy(), self.grouped
            )
        )

    def steps(self, delta: np.ndarray, keep, move, momentum: float, bound: float) -> None:
        mlp_kernels.sign_gradient_steps(
            self.actor, self.critic, self.states, delta, self.grouped, keep, move, momentum, bound
        )


def sign_gradient_steps(
    gradient: Callable[[torch.Tensor], torch.Tensor],
    delta: torch.Tensor,
    keep: np.ndarray,
    move: np.ndarray,
    momentum: float = 0.0,
    bound: float = math.inf,
) -> None:
    """The iterations of a signed-gradient attack on ``delta`` (float32), in place: for
    ``k < len(keep)``

        g_k = gradient(δ_k)          (with momentum β: g_k ← β·g_{k−1} + (1 − β)·g_k)
        δ_{k+1} = clip(keep_k·δ_k + move_k·sign(g_k), −bound, bound)

    in float32 (``keep``, ``move``, β and 1 − β rounded to it). Frank–Wolfe (Algorithm 2) is
    ``keep = 1 − F_k``, ``move = F_k·ε`` and no bound; PGD ``keep = 1``, ``move`` its step
    size and ``bound = ε``. A compiled gradient (:func:`gradient_function` where
    :func:`skyshield.mlp_kernels.applies`) runs every iteration in one compiled call, equal
    bit for bit to this NumPy loop over its gradients (tested): at a decision's 32 states an
    iteration's few NumPy operations cost about as much as its gradient."""
    keep = np.asarray(keep, dtype=np.float32)
    move = np.asarray(move, dtype=np.float32)
    d = delta.numpy()  # δ is updated in place through this NumPy view
    if isinstance(gradient, _CompiledGradient) and d.dtype == np.float32 and d.flags.c_contiguous:
        gradient.steps(d, keep, move, momentum, bound)
        return
    beta, rest = np.float32(momentum), np.float32(1 - momentum)
    average = np.zeros_like(d)
    for k in range(len(keep)):
        g = gradient(delta).detach().numpy()
        if momentum:
            average = beta * average + rest * g
            g = average
        d *= keep[k]
        d += np.sign(g) * move[k]
        if bound < math.inf:
            np.clip(d, -bound, bound, out=d)


#: ``module → (its mlp_layers list, that list as a stack of one, and as mlp_kernels
#: arrays)``: the views are made once per set of weights, not at every attack (a
#: meta-policy decision attacks 10 times).
_STACKS_OF_ONE: weakref.WeakKeyDictionary[Any, tuple] = weakref.WeakKeyDictionary()


def _stack_of_one(module: object) -> tuple[list, mlp_kernels.Arrays] | None:
    """:func:`~skyshield.networks.mlp_layers` of ``module`` shaped as a stack of one MLP
    (``(1, out, in)``, ``(1, in, out)``, ``(1, 1, out)``), and as the compiled kernels'
    arrays (views of the same memory); None for a module that is not a SkyShield MLP."""
    layers = mlp_layers(module)
    if layers is None:
        return None
    cached = _STACKS_OF_ONE.get(module)
    if cached is not None and cached[0] is layers:  # mlp_layers rebuilds after an update
        return cached[1]
    one = [(w[None], wt[None], b[None, None]) for w, wt, b in layers]
    entry = one, mlp_kernels.as_arrays(one)
    _STACKS_OF_ONE[module] = (layers, entry)
    return entry


def kernel_arrays(module: object) -> mlp_kernels.Arrays | None:
    """A SkyShield MLP as :mod:`skyshield.mlp_kernels` arrays of a stack of one (cached, as
    the attacks use them); None for any other module."""
    entry = _stack_of_one(module)
    return None if entry is None else entry[1]


def _stacked_gradient(actor, critic, z):
    """The gradient function for ``S`` stacked targets on states ``(S, W, n)``; layers are
    ``(W, Wᵀ, b)`` shaped ``(S, out, in)``, ``(S, in, out)``, ``(S, 1, out)``.

    This torch chain is the reference of the compiled one (:class:`_CompiledGradient`),
    which the callers take where :func:`skyshield.mlp_kernels.applies`."""
    n_obs = z.shape[-1]
    w0, _, b0 = critic[0]
    with torch.no_grad():
        # What does not depend on δ: both first layers on z, the critic's weights on the
        # action (negated, so that the chain below ends in −∇Q), ∂Q/∂(last hidden layer).
        actor_z = torch.baddbmm(actor[0][2], z, actor[0][1])
        critic_z = torch.baddbmm(b0, z, w0[:, :, :n_obs].transpose(1, 2))
        w0_action_t = w0[:, :, n_obs:].transpose(1, 2).contiguous()
        minus_w0_action = -w0[:, :, n_obs:]
        w_last = critic[-1][0].expand(-1, z.shape[1], -1)
        ones = torch.ones(1)

    def gradient(delta: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            x = torch.relu(torch.baddbmm(actor_z, delta, actor[0][1]))
            actor_hidden = [x]
            for _, weight_t, bias in actor[1:-1]:
                x = torch.relu(torch.baddbmm(bias, x, weight_t))
                actor_hidden.append(x)
            action = torch.tanh(torch.baddbmm(actor[-1][2], x, actor[-1][1]))
            # The critic from its first layer (its z part precomputed) to its last ReLU.
            hidden = [torch.relu(torch.baddbmm(critic_z, action, w0_action_t))]
            for _, weight_t, bias in critic[1:-1]:
                hidden.append(torch.relu(torch.baddbmm(bias, hidden[-1], weight_t)))
            grad = w_last
            for i in range(len(hidden) - 1, 0, -1):
                grad = torch.bmm(_relu_backward(grad, hidden[i]), critic[i][0])
            grad = torch.bmm(_relu_backward(grad, hidden[0]), minus_w0_action)  # −∂Q/∂a
            grad = grad * torch.addcmul(ones, action, action, value=-1.0)  # through tanh
            for i in range(len(actor) - 1, -1, -1):
                grad = torch.bmm(grad, actor[i][0])
                if i > 0:
                    grad = _relu_backward(grad, actor_hidden[i - 1])
            return grad

    return gradient


def _per_row_function(target, z):
    """Each row through its own target: the rows of each target as one group of a compiled
    pass, or (the torch reference) one padded stacked pass, when every target is a SkyShield
    MLP of one shape; otherwise target by target."""
    nets = [mlp_layers(t.actor) for t in target.targets]
    nets += [mlp_layers(t.critic) for t in target.targets]
    cached = target.cache.get("nets")
    if cached is None or any(a is not b for a, b in zip(nets, cached, strict=True)):
        # Once per PerRowTargets and set of weights (mlp_layers rebuilds after an update):
        # the targets' layers stacked, and as mlp_kernels arrays.
        k = len(target.targets)
        actor, critic = stack_layers(nets[:k]), stack_layers(nets[k:])
        stacks = False if actor is None or critic is None else [actor, critic]
        arrays = [mlp_kernels.as_arrays(part) for part in stacks] if stacks else None
        target.cache.update(nets=nets, layers=stacks, arrays=arrays)
    stacks = target.cache["layers"]
    if stacks and mlp_kernels.applies(len(z)):
        actor, critic = target.cache["arrays"]
        return _CompiledGradient(actor, critic, z, mlp_kernels.groups(target.index.numpy()))
    if stacks is False:

        def one_by_one(delta):
            out = torch.empty_like(z)
            for k, rows in target.groups():
                out[rows] = actor_loss_gradient(target.targets[k], z[rows], delta[rows])
            return out

        return one_by_one
    # The padded layout of this batch: row i goes to place[i] of slot slot_of[i]; a target
    # with many rows gets several slots of one width, so that padding stays small however
    # unevenly the rows are spread over the targets.
    present, group = torch.unique(target.index, return_inverse=True)
    counts = torch.bincount(group, minlength=len(present))
    width = slot_width(counts)
    slots_per_target = (counts + width - 1) // width
    first_slot = torch.cumsum(slots_per_target, 0) - slots_per_target
    order = torch.argsort(group, stable=True)
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.empty_like(group)
    rank[order] = torch.arange(len(group)) - starts[group[order]]
    slot_of = first_slot[group] + torch.div(rank, width, rounding_mode="floor")
    place = rank % width
    slot_target = present.repeat_interleave(slots_per_target)
    actor, critic = (
        [(w[slot_target], wt[slot_target], b[slot_target][:, None, :]) for w, wt, b in part]
        for part in stacks
    )
    slots = len(slot_target)

    def pad(x):
        out = x.new_zeros((slots, width, x.shape[1]))
        out[slot_of, place] = x
        return out

    gradient = _stacked_gradient(actor, critic, pad(z))
    return lambda delta: gradient(pad(delta))[slot_of, place]


#: Narrowest slot of the padded per-row layout (narrower batched products lose efficiency).
MIN_SLOT_WIDTH = 32


def slot_width(counts: torch.Tensor) -> int:
    """The slot width of the padded per-row layout for targets with ``counts`` rows: of the
    widths ``⌈max/j⌉`` (at least :data:`MIN_SLOT_WIDTH`, unless every target has fewer rows),
    the one that pads least (ties: the widest). One width ``max`` (one slot per target) pads
    every target to the busiest one's rows: with one member acting on most rows of a
    meta-policy's batch that is several times the work."""
    rows = counts.tolist()
    most = max(rows)
    best, best_total = most, None
    for j in range(1, most + 1):
        width = -(-most // j)
        if width < MIN_SLOT_WIDTH and width < most:
            break
        total = sum(-(-c // width) for c in rows) * width
        if best_total is None or total < best_total:
            best, best_total = width, total
    return best


def _autograd_gradient(target, z, delta):
    d = delta.detach().clone().requires_grad_(True)
    with torch.enable_grad():
        loss = -target.critic(z, target.actor(z + d)).sum()
        (grad,) = torch.autograd.grad(loss, d)
    return grad


def _relu_backward(grad, activation):
    """``grad`` where the ReLU's output ``activation`` is positive, else 0: ReLU's own
    backward kernel (several times faster than ``grad * (activation > 0)`` on CPU)."""
    return torch.ops.aten.threshold_backward(grad, activation, 0.0)


def _setup(target: Differentiable | None, obs: np.ndarray, attack: ObservationAttack):
    if target is None:
        raise ConfigError(f"{attack!r} is white-box and needs a target with actor and critic")
    obs = np.asarray(obs, dtype=np.float64)
    z = target.normalize(torch.from_numpy(obs).float()).detach()
    return obs, z


class FrankWolfeAttack(ObservationAttack):
    """Frank–Wolfe self-induced attack (Algorithm 2; Chen et al. 2020 with ``momentum``).

    ``δ_0 = 2ε·U(−½, ½)``; for ``k = 0 … N−1``: ``g_k = ∇L_π(z + δ_k)`` (averaged with
    ``β₁`` if momentum), LMO ``s_k = ε·sign(g_k)``, ``F_k = c/(k + c)``,
    ``δ_{k+1} = F_k s_k + (1 − F_k) δ_k``. A convex combination of points of the ball, so
    ``‖δ‖∞ ≤ ε`` without projection.

    Args:
        eps: budget; steps: N; c: step-size constant; momentum: β₁ (0 = plain FW).
    """

    name = "frank-wolfe"

    def __init__(
        self, eps: float, steps: int = 10, c: float = 2.0, momentum: float = 0.0, seed: int = 0
    ) -> None:
        super().__init__(eps, seed)
        if steps < 1 or c <= 0 or not 0 <= momentum < 1:
            raise ConfigError("frank-wolfe needs steps ≥ 1, c > 0 and momentum in [0, 1)")
        self.steps, self.c, self.momentum = int(steps), float(c), float(momentum)

    def delta(self, target: Differentiable, z: torch.Tensor) -> torch.Tensor:
        """The perturbation δ_N in normalised units for normalised states ``z``."""
        with mlp_kernels.one_blas_thread:  # once for every iteration's gradient
            return self._delta(target, z)

    def random_start(self, shape: tuple[int, ...]) -> torch.Tensor:
        """``δ_0 = 2ε·U(−½, ½)`` (float32), from the attack's generator."""
        return 2 * self.eps * (torch.rand(shape, generator=self.torch_rng) - 0.5)

    def schedule(self) -> tuple[np.ndarray, np.ndarray]:
        """``keep = 1 − F_k`` and ``move = F_k·ε`` (float32) of :func:`sign_gradient_steps`.

        δ ← (1 − F)·δ + F·ε·sign(g): F·ε is rounded to float32 as the product F·(ε·sign g)
        would be, so δ is bit for bit that of the out-of-place formula."""
        f = self.c / (np.arange(self.steps) + self.c)  # F_k
        return (1 - f).astype(np.float32), f.astype(np.float32) * np.float32(self.eps)

    def _delta(self, target: Differentiable, z: torch.Tensor) -> torch.Tensor:
        delta = self.random_start(z.shape)
        keep, move = self.schedule()
        sign_gradient_steps(gradient_function(target, z), delta, keep, move, self.momentum)
        return delta

    def perturb(self, obs, target=None):
        obs, z = _setup(target, obs, self)
        return normalised_delta_to_raw(target, obs, self.delta(target, z))


class PGDAttack(ObservationAttack):
    """Projected gradient descent on the L∞ ball (Madry et al.): random start in the ball,
    ``steps`` signed-gradient steps of ``step_size`` (default ``2.5ε/steps``), projection by
    clipping."""

    name = "pgd"

    def __init__(
        self, eps: float, steps: int = 50, step_size: float | None = None, seed: int = 0
    ) -> None:
        super().__init__(eps, seed)
        if steps < 1:
            raise ConfigError("pgd needs steps ≥ 1")
        self.steps = int(steps)
        self.step_size = 2.5 * self.eps / self.steps if step_size is None else float(step_size)

    def perturb(self, obs, target=None):
        obs, z = _setup(target, obs, self)
        delta = self.eps * (2 * torch.rand(z.shape, generator=self.torch_rng) - 1)
        keep, move = np.ones(self.steps), np.full(self.steps, self.step_size)
        with mlp_kernels.one_blas_thread:  # once for every iteration's gradient
            gradient = gradient_function(target, z)
            sign_gradient_steps(gradient, delta, keep, move, bound=self.eps)
        return normalised_delta_to_raw(target, obs, delta)


class FGSMAttack(ObservationAttack):
    """Fast gradient sign method: one step ``δ = ε·sign(∇L_π(z))``."""

    name = "fgsm"

    def perturb(self, obs, target=None):
        obs, z = _setup(target, obs, self)
        delta = self.eps * torch.sign(actor_loss_gradient(target, z, torch.zeros_like(z)))
        return normalised_delta_to_raw(target, obs, delta)


class UniformNoiseAttack(ObservationAttack):
    """Uniform random noise ``δ ~ U(−ε, ε)`` per dimension (a black-box baseline).

    Without a target, ε is in raw units (metres); with one, in its normalised units."""

    name = "uniform"
    white_box = False

    def perturb(self, obs, target=None):
        obs = np.asarray(obs, dtype=np.float64)
        delta = self.rng.uniform(-self.eps, self.eps, size=obs.shape)
        if target is None:
            return obs + delta
        return obs + delta * target.obs_std.numpy().astype(np.float64)
