"""Value-distribution shift under self-induced attacks (eqs 15–20).

For a batch of states Φ and the self-induced adversarial states Φ_adv (Frank–Wolfe on the
nominal DDPG policy, Algorithm 2):

* ``Z = Q_DDPG(Φ, π(Φ))``                                   (eq 15, the clean reference)
* ``Z_adv = Q_DDPG(Φ_adv, π(Φ_adv))``  → ``d_ε = W1(Z, Z_adv)``         (eqs 17, 18)
* ``Z_AR^α = Q_AR^α(Φ_adv, αν(Φ_adv) + (1−α)μ(Φ_adv))`` → ``d^α_ε = W1(Z, Z_AR^α)``  (15, 16)
* ``d = {d_ε, d^α1_ε, …}`` (eq 19) and ``p_true = k_mult·d_min/d`` (eq 20).

The robust members act on the adversarial states (the paper: "using the robust action policy
the corresponding adversarial action a_adv is obtained"). Each member normalises Φ_adv with
its own statistics.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, cast

import numpy as np
import torch
from scipy.stats import wasserstein_distance

from skyshield import mlp_kernels
from skyshield.agents.normalizer import standardize
from skyshield.agents.policy import TrainedAgent
from skyshield.agents.stacked import StackedMLP, critic_forward
from skyshield.attacks.base import ObservationAttack
from skyshield.attacks.gradient import FrankWolfeAttack, kernel_arrays
from skyshield.networks import mlp_layers, stack_layers
from skyshield.policies import DifferentiablePolicy

#: Default k_mult: the least-shifted arm succeeds w.p. 0.9, the others in proportion.
K_MULT = 0.9


def wasserstein_1(u: np.ndarray, v: np.ndarray) -> float:
    """W1 between two empirical distributions of equal size: the mean gap of the sorted
    samples (exact; equals ``scipy.stats.wasserstein_distance``)."""
    u, v = np.sort(np.asarray(u, dtype=np.float64)), np.sort(np.asarray(v, dtype=np.float64))
    if u.size != v.size:
        return float(wasserstein_distance(u, v))
    return float(np.mean(np.abs(u - v)))


def values(agent: DifferentiablePolicy, obs: np.ndarray, mixed: bool) -> np.ndarray:
    """``Q(Φ, a(Φ))`` of one agent on raw states, ``a`` its mixed action or its μ."""
    with torch.no_grad():
        z = agent.normalize(torch.from_numpy(np.asarray(obs, dtype=np.float64)).float())
        action = agent.mixed_action(z) if mixed else agent.actor(z)
        return agent.critic(z, action).numpy().astype(np.float64)


class StackedValues:
    """``Q(Φ_s, a_s(Φ_s))`` of several agents, each on its own states, in one batched pass.

    Slot ``s`` holds an agent (its normaliser, actor, adversary and critic stacked with the
    others') and whether it acts with its mixed action; calling it on states ``(S, N, 9)``
    gives the same values as :func:`values` slot by slot, to float rounding (batched instead
    of separate matmuls). It replaces K + 1 small forward passes of the online meta-policy's
    decision by one, a compiled one (:mod:`skyshield.mlp_kernels`) for a decision's few
    states.

    Use :meth:`build`, which returns None when the agents are not all SkyShield MLPs of one
    shape with one clip bound (then :func:`values` serves, agent by agent).
    """

    def __init__(
        self,
        actor: StackedMLP,
        adversary: StackedMLP | None,
        critic: StackedMLP,
        mean: torch.Tensor,
        std: torch.Tensor,
        clip: float,
        alphas: Sequence[float],
        mixes: Sequence[bool],
    ) -> None:
        self.actor, self.adversary, self.critic = actor, adversary, critic
        self.mean, self.std, self.clip = mean, std, clip
        # The same networks as mlp_kernels arrays, for small batches (copied once, as the
        # stacked networks copy the agents' weights).
        self.arrays = (
            _kernel_arrays(actor),
            None if adversary is None else _kernel_arrays(adversary),
            _kernel_arrays(critic),
        )
        # The adversary is stacked over the mixed slots only (``adversary`` slot j is
        # slot ``mixed[j]``); 1 − α and α as the agents' own mixed_action computes them.
        self.mixed = torch.tensor([s for s, m in enumerate(mixes) if m], dtype=torch.long)
        chosen = [float(a) for a, m in zip(alphas, mixes, strict=True) if m]
        self.alpha = torch.tensor(chosen).view(-1, 1, 1)
        self.one_minus_alpha = torch.tensor([1.0 - a for a in chosen]).view(-1, 1, 1)
        self.alpha_values = np.asarray(chosen, dtype=np.float64)

    @classmethod
    def build(
        cls, agents: Sequence[DifferentiablePolicy], mixed: Sequence[bool]
    ) -> StackedValues | None:
        normalizers = [getattr(a, "normalizer", None) for a in agents]
        alphas = [float(getattr(a, "alpha", 0.0)) for a in agents]
        mixes = [
            bool(m) and getattr(a, "adversary", None) is not None and alpha != 0.0
            for a, m, alpha in zip(agents, mixed, alphas, strict=True)
        ]
        actors = [mlp_layers(getattr(a, "actor", None)) for a in agents]
        adversaries = [
            mlp_layers(getattr(a, "adversary", None))
            for a, mix in zip(agents, mixes, strict=True)
            if mix
        ]
        critics = [mlp_layers(getattr(a, "critic", None)) for a in agents]
        stacks = [stack_layers(nets) for nets in (actors, critics)]
        mixed_stack = stack_layers(adversaries) if adversaries else []
        clips = {getattr(n, "clip", None) for n in normalizers}
        if None in stacks or mixed_stack is None or None in normalizers or len(clips) != 1:
            return None

        def stacked(layers: Any, squash: bool) -> StackedMLP:
            return StackedMLP([t for _, wt, b in layers for t in (wt, b[:, None, :])], squash)

        stats = [cast(Any, n).tensors() for n in normalizers]
        return cls(
            stacked(stacks[0], True),
            stacked(mixed_stack, True) if adversaries else None,
            stacked(stacks[1], False),
            torch.stack([m for m, _ in stats])[:, None, :],
            torch.stack([s for _, s in stats])[:, None, :],
            float(cast(float, clips.pop())),
            alphas,
            mixes,
        )

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Values ``(S, N)`` (float64) for raw states ``(S, N, 9)``."""
        with torch.no_grad():
            x = torch.from_numpy(np.asarray(obs, dtype=np.float64)).float()
            z = standardize(x, self.mean, self.std, self.clip)
            if mlp_kernels.applies(z.shape[0] * z.shape[1]):
                actor, adversary, critic = self.arrays
                out = mlp_kernels.values(
                    actor, adversary, critic, self.mixed.numpy(), self.alpha_values, z.numpy()
                )
                return out.astype(np.float64)
            action = self.actor(z)
            if self.adversary is not None:
                at = self.mixed
                action[at] = self.one_minus_alpha * action[at] + self.alpha * self.adversary(z[at])
            return critic_forward(self.critic, z, action).numpy().astype(np.float64)


def _copied(net: mlp_kernels.Arrays) -> mlp_kernels.Arrays:
    ws, wts, bs = (tuple(a.copy() for a in part) for part in net)
    return ws, wts, bs


def _kernel_arrays(net: StackedMLP) -> mlp_kernels.Arrays:
    """A :class:`StackedMLP` of ``[Wᵀ0, b0, …]`` (as :meth:`StackedValues.build` makes them)
    as :mod:`skyshield.mlp_kernels` arrays."""
    pairs = list(zip(net.params[::2], net.params[1::2], strict=True))
    return mlp_kernels.as_arrays([(wt.transpose(1, 2), wt, b) for wt, b in pairs])


def attacked_values(
    reference: DifferentiablePolicy,
    members: Sequence[DifferentiablePolicy],
    obs: np.ndarray,
    obs_adv: np.ndarray,
    stacked: StackedValues | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """``Z`` (eq 15, clean) and, per arm ``[reference, *members]``, its values on the
    adversarial states (eqs 17 and 15) as rows of a ``(K, N)`` array.

    ``stacked``: a :class:`StackedValues` of ``[reference, reference, *members]`` with
    ``mixed = [False, False, True, …]`` computes all of them in one pass.
    """
    if stacked is not None:
        inputs = np.stack([obs, *([obs_adv] * (len(members) + 1))])
        out = stacked(inputs)
        return out[0], out[1:]
    clean = values(reference, obs, mixed=False)
    attacked = [values(reference, obs_adv, mixed=False)]
    attacked += [values(member, obs_adv, mixed=True) for member in members]
    return clean, np.stack(attacked)


class SelfInducedValues:
    """The self-induced attack on the reference (Algorithm 2), then ``Z`` and the arms'
    values on its adversarial states (eqs 15–17): ``__call__(obs, attack)`` is
    ``attacked_values(reference, members, obs, attack.perturb(obs, reference), stacked)``,
    ``stacked`` the :class:`StackedValues` of ``[reference, reference, *members]``.

    Where the reference is a :class:`~skyshield.agents.policy.TrainedAgent` of SkyShield
    MLPs, the arms stack, the attack is a :class:`FrankWolfeAttack` and the compiled kernels
    apply, the whole of it is one compiled call
    (:func:`skyshield.mlp_kernels.self_induced_values`) with the same bits (tested). Built
    once from the arms' weights, which it copies (as :class:`StackedValues` does): the online
    meta-policy makes one at its first decision. ``stack=False`` computes agent by agent
    (:func:`attacked_values` without ``stacked``), the reference of the stacked passes;
    ``fuse=False`` runs the composition as written (the reference of the fused call).
    """

    def __init__(
        self,
        reference: DifferentiablePolicy,
        members: Sequence[DifferentiablePolicy],
        stack: bool = True,
        fuse: bool = True,
    ) -> None:
        self.reference, self.members = reference, list(members)
        slots = [reference, reference, *self.members]
        mixed = [False, False, *([True] * len(self.members))]
        # stack=False: agent by agent, the values' reference path.
        self.stacked = StackedValues.build(slots, mixed) if stack else None
        self.networks: mlp_kernels.SelfInducedNetworks | None = None
        stacked = self.stacked
        if not fuse or stacked is None or type(reference) is not TrainedAgent:
            return
        actor, critic = kernel_arrays(reference.actor), kernel_arrays(reference.critic)
        if actor is None or critic is None:
            return
        self.networks = mlp_kernels.self_induced_networks(
            (
                _copied(actor),
                _copied(critic),
                reference.obs_mean.numpy(),
                reference.obs_std.numpy(),
                reference.normalizer.clip,
            ),
            (*stacked.arrays, stacked.mixed.numpy(), stacked.alpha_values),
            (stacked.mean.numpy(), stacked.std.numpy(), stacked.clip),
        )

    def __call__(self, obs: np.ndarray, attack: ObservationAttack) -> tuple[np.ndarray, np.ndarray]:
        """``Z`` ``(N,)`` and the values of ``[reference, *members]`` on the states ``attack``
        makes of them ``(K, N)`` (float64), for raw states ``obs`` ``(N, 9)``."""
        obs = np.asarray(obs, dtype=np.float64)
        slots = len(self.members) + 2
        if (
            self.networks is not None
            and type(attack) is FrankWolfeAttack
            and obs.ndim == 2
            and mlp_kernels.applies(slots * len(obs))
        ):
            keep, move = attack.schedule()
            start = attack.random_start(obs.shape).numpy()
            out = mlp_kernels.self_induced_values(
                self.networks, obs, start, keep, move, attack.momentum
            ).astype(np.float64)
            return out[0], out[1:]
        adv = attack.perturb(obs, self.reference)
        return attacked_values(self.reference, self.members, obs, adv, self.stacked)


def segment_shifts(clean: np.ndarray, attacked: np.ndarray, counts: Sequence[int]) -> np.ndarray:
    """``d`` (eq 19) ``(len(counts), K)`` for consecutive segments of ``counts`` rows each
    (the online meta-policy: one segment per env window); ``attacked`` is ``(K, N)``."""
    attacked = np.asarray(attacked, dtype=np.float64)
    out = np.empty((len(counts), attacked.shape[0]))
    start = 0
    for row, count in enumerate(counts):
        part = slice(start, start + int(count))
        reference = np.sort(np.asarray(clean[part], dtype=np.float64))
        out[row] = np.abs(np.sort(attacked[:, part], axis=1) - reference).mean(axis=1)
        start += int(count)
    return out


def value_shifts(
    reference: DifferentiablePolicy,
    members: Sequence[DifferentiablePolicy],
    obs: np.ndarray,
    obs_adv: np.ndarray,
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """``d`` over ``[reference, *members]`` and the value samples behind it."""
    clean, attacked = attacked_values(reference, members, obs, obs_adv)
    d = segment_shifts(clean, attacked, [len(clean)])[0]
    names = [reference.name, *(m.name for m in members)]
    return d, {"clean": clean, **dict(zip(names, list(attacked), strict=True))}


def true_probabilities(d: np.ndarray, k_mult: float = K_MULT) -> np.ndarray:
    """Eq 20, ``p_k = k_mult·d_min/d_k``; an arm with ``d_k = 0`` gets ``k_mult`` (when
    ``d_min = 0`` every other arm gets 0)."""
    d = np.asarray(d, dtype=np.float64)
    if not 0 < k_mult <= 1:
        raise ValueError(f"k_mult must lie in (0, 1], got {k_mult}")
    if (d < 0).any() or not np.isfinite(d).all():
        raise ValueError("shifts must be finite and non-negative")
    d_min = d.min()
    out = np.empty_like(d)
    zero = d == 0
    out[zero] = k_mult
    out[~zero] = k_mult * d_min / d[~zero]
    return out


def self_induced_shift(
    reference: DifferentiablePolicy,
    members: Sequence[DifferentiablePolicy],
    obs: np.ndarray,
    eps: float,
    steps: int = 10,
    seed: int = 0,
    k_mult: float = K_MULT,
):
    """Frank–Wolfe on the reference, then ``(d, p_true, samples)`` at budget ``eps``."""
    attack = FrankWolfeAttack(eps, steps=steps, seed=seed)
    obs = np.asarray(obs, dtype=np.float64)
    obs_adv = attack.perturb(obs, reference) if eps > 0 else obs
    d, samples = value_shifts(reference, members, obs, obs_adv)
    return d, true_probabilities(d, k_mult), samples
