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

import numpy as np
import torch
from scipy.stats import wasserstein_distance

from skyshield.attacks.gradient import FrankWolfeAttack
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


def attacked_values(
    reference: DifferentiablePolicy,
    members: Sequence[DifferentiablePolicy],
    obs: np.ndarray,
    obs_adv: np.ndarray,
) -> tuple[np.ndarray, list[np.ndarray]]:
    """``Z`` (eq 15, clean) and, per arm ``[reference, *members]``, its values on the
    adversarial states (eqs 17 and 15)."""
    clean = values(reference, obs, mixed=False)
    attacked = [values(reference, obs_adv, mixed=False)]
    attacked += [values(member, obs_adv, mixed=True) for member in members]
    return clean, attacked


def segment_shifts(
    clean: np.ndarray, attacked: Sequence[np.ndarray], counts: Sequence[int]
) -> np.ndarray:
    """``d`` (eq 19) ``(len(counts), K)`` for consecutive segments of ``counts`` rows each
    (the online meta-policy: one segment per env window)."""
    out = np.empty((len(counts), len(attacked)))
    start = 0
    for row, count in enumerate(counts):
        part = slice(start, start + int(count))
        out[row] = [wasserstein_1(clean[part], z[part]) for z in attacked]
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
    return d, {"clean": clean, **dict(zip(names, attacked, strict=True))}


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
