"""Actor and critic MLPs shared by every agent (3 × 128 hidden units by default).

They sit below the agents and the attacks: an attack recognises these two modules and takes
their hand-written gradient (:func:`skyshield.attacks.actor_loss_gradient`) without knowing
anything about how they were trained.
"""

from __future__ import annotations

import weakref
from collections.abc import Sequence
from typing import Any

import torch
from torch import nn


def mlp(in_dim: int, out_dim: int, hidden: Sequence[int] = (128, 128, 128)) -> nn.Sequential:
    """``Linear → ReLU`` for each hidden size, then a final ``Linear``."""
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(in_dim, width), nn.ReLU()]
        in_dim = width
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """Deterministic policy μ(s) ∈ [−1, 1]^act_dim (tanh output)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int] = (128, 128, 128)):
        super().__init__()
        self.net = mlp(obs_dim, act_dim, hidden)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(obs))


class Critic(nn.Module):
    """Action value Q(s, a) from the concatenated observation and action."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int] = (128, 128, 128)):
        super().__init__()
        self.net = mlp(obs_dim + act_dim, 1, hidden)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, action], dim=-1)).squeeze(-1)


#: One layer as ``(W, Wᵀ contiguous, b)``, detached.
Layer = tuple[torch.Tensor, torch.Tensor, torch.Tensor]

#: Per Actor/Critic: its parameters, their versions when read, and its layers (an in-place
#: update of a weight changes its version and invalidates the entry).
_LAYERS: weakref.WeakKeyDictionary[Any, tuple] = weakref.WeakKeyDictionary()


def mlp_layers(module: object) -> list[Layer] | None:
    """``(W, Wᵀ, b)`` of each layer of an :class:`Actor` or :class:`Critic` (None for any
    other module), detached and cached.

    The attacks' hand-written gradients and the meta-policy's stacked values compute with
    these tensors directly: reading module attributes and transposing at each of PGD's
    gradient calls cost more than the arithmetic at small batches.
    """
    cached = _LAYERS.get(module) if isinstance(module, nn.Module) else None
    if cached is not None:
        tensors, versions, found = cached
        if all(t._version == v for t, v in zip(tensors, versions, strict=True)):
            return found
    if not isinstance(module, Actor | Critic) or type(module) not in (Actor, Critic):
        return None  # a subclass may compute something else
    seq = list(module.net)
    linears = seq[::2]
    if not all(isinstance(m, nn.Linear) for m in linears) or not all(
        isinstance(m, nn.ReLU) for m in seq[1::2]
    ):
        return None
    layers: list[Layer] = []
    params: list[torch.Tensor] = []
    for linear in linears:
        assert isinstance(linear, nn.Linear)
        weight, bias = linear.weight.detach(), linear.bias.detach()
        layers.append((weight, weight.t().contiguous(), bias))
        params += [linear.weight, linear.bias]
    _LAYERS[module] = (params, [p._version for p in params], layers)
    return layers


def actor_actions(actor: nn.Module, z: torch.Tensor) -> torch.Tensor:
    """``actor(z)`` without autograd: for an :class:`Actor`, the same ``F.linear``, ReLU and
    tanh as its forward (so the same bits) on its cached :func:`mlp_layers`, which skips the
    nine module calls of ``Sequential`` (about 15 µs of a one-row ``predict``); any other
    module, or an Actor with forward hooks (its own, its layers' or global ones), is called
    as it is."""
    layers = mlp_layers(actor) if type(actor) is Actor and not _hooked(actor) else None
    with torch.no_grad():
        if layers is None:
            return actor(z)
        last = len(layers) - 1
        for i, (weight, _, bias) in enumerate(layers):
            z = nn.functional.linear(z, weight, bias)
            z = torch.relu(z) if i < last else torch.tanh(z)
        return z


def _hooked(module: nn.Module) -> bool:
    """Whether calling ``module`` would run a forward hook (True if this torch keeps its hooks
    elsewhere: then the module is called)."""
    hooks = nn.modules.module
    try:
        if hooks._global_forward_hooks or hooks._global_forward_pre_hooks:
            return True
        return any(m._forward_hooks or m._forward_pre_hooks for m in module.modules())
    except AttributeError:
        return True


def stack_layers(nets: Sequence[list[Layer] | None]) -> list[Layer] | None:
    """Layer by layer, the ``(W, Wᵀ, b)`` of several MLPs stacked to ``(S, …)`` tensors, or
    None when one of them is missing (not a SkyShield MLP) or their shapes differ."""
    if not nets or any(net is None for net in nets):
        return None
    present = [net for net in nets if net is not None]
    if len({tuple(tuple(w.shape) for w, _, _ in net) for net in present}) != 1:
        return None
    return [
        (
            torch.stack([net[i][0] for net in present]),
            torch.stack([net[i][1] for net in present]),
            torch.stack([net[i][2] for net in present]),
        )
        for i in range(len(present[0]))
    ]
