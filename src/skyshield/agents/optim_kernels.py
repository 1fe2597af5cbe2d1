"""The stacked optimisers' steps, each fused into one compiled pass over the parameters (Numba).

A step of :class:`~skyshield.agents.stacked.StackedAdam` or
:class:`~skyshield.agents.stacked.LangevinSGD` is a handful of elementwise formulas per
parameter. Written as PyTorch operations each formula is its own pass over the ``(P, total)``
tensors (about a dozen passes for SGLD); these kernels read and write every array once.
Members outside ``active`` are skipped, state included, and every element is computed by the
same scalar float32 formula wherever it lies (no fast-math, no contraction), so a member's
result never depends on the other members or on which of them are masked: a population's
member is updated exactly as it would be alone. Division follows NumPy's error model (no
Python ``ZeroDivisionError`` check, which would keep the loops from vectorising).

The arrays are NumPy views of the optimisers' torch tensors (``Tensor.numpy()`` shares the
memory), updated in place; the loop is serial (the training jobs run one process per core).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, error_model="numpy")
def adam_step(p, g, m, v, active, lr, beta1, beta2, eps, c1, c2):  # pragma: no cover - compiled
    """Adam (Kingma and Ba): ``m ← m + (1−β₁)(g − m)``, ``v ← v + (1−β₂)(g² − v)``,
    ``p ← p − η·(m/c₁)/(√v/c₂ + ε)`` with the per-member bias corrections ``c₁ = 1 − β₁ᵗ``
    and ``c₂ = √(1 − β₂ᵗ)``.

    A moment that falls below float32's smallest normal number (1.2e-38) is stored as zero.
    The moments of a parameter whose gradient is exactly zero (a dead ReLU unit's) decay
    geometrically and would otherwise spend many steps as subnormal numbers, each of whose
    operations costs the CPU a slow microcode assist: a quarter of the critic's first moments
    were subnormal after a few training episodes, which made this step 2–6× slower. The
    rule is arithmetic, not a CPU mode, so it is the same on every thread and machine."""
    w1 = np.float32(1.0 - beta1)
    w2 = np.float32(1.0 - beta2)
    lr32, eps32 = np.float32(lr), np.float32(eps)
    tiny, zero = np.float32(np.finfo(np.float32).tiny), np.float32(0.0)
    for i in range(p.shape[0]):
        if not active[i]:
            continue
        c1i, c2i = np.float32(c1[i]), np.float32(c2[i])
        for j in range(p.shape[1]):
            gj = g[i, j]
            mj = m[i, j] + w1 * (gj - m[i, j])
            vj = v[i, j] + w2 * (gj * gj - v[i, j])
            mj = mj if abs(mj) >= tiny else zero
            vj = vj if vj >= tiny else zero
            m[i, j] = mj
            v[i, j] = vj
            p[i, j] = p[i, j] - lr32 * ((mj / c1i) / (np.sqrt(vj) / c2i + eps32))


@njit(cache=True, nogil=True, error_model="numpy")
def sgld_moments_step(
    p, g, buf, mean, var, noise, psi, active, lr, momentum, weight_decay, rho
):  # pragma: no cover - compiled
    """SGD with momentum and weight decay plus the preconditioned SGLD noise of eq D4
    (``moments``): ``g ← g + λp``; for a member with ψ > 0, ``μ_t = μ + (1−ρ)(g − μ)``,
    ``C_t = ρC + (1−ρ)(g − μ_t)(g − μ)``, ``d = g + ψ(μ_t + √C_t·ξ)``, else ``d = g``; then
    ``buf ← m·buf + d`` (``d`` itself without momentum) and ``p ← p − η·buf``."""
    w = np.float32(1.0 - rho)
    rho32, lr32 = np.float32(rho), np.float32(lr)
    mom, wd = np.float32(momentum), np.float32(weight_decay)
    zero = np.float32(0.0)
    for i in range(p.shape[0]):
        if not active[i]:
            continue
        ps = np.float32(psi[i])
        for j in range(p.shape[1]):
            gj = g[i, j] + wd * p[i, j]
            d = gj
            if ps != zero:
                old = mean[i, j]
                mu = old + w * (gj - old)
                c = var[i, j] * rho32 + w * ((gj - mu) * (gj - old))
                mean[i, j] = mu
                var[i, j] = c
                d = gj + ps * (mu + np.sqrt(max(c, zero)) * noise[i, j])
            if mom != zero:
                d = buf[i, j] * mom + d
                buf[i, j] = d
            p[i, j] = p[i, j] - lr32 * d


@njit(cache=True, nogil=True, error_model="numpy")
def sgld_rmsprop_step(
    p, g, buf, var, noise, psi, active, lr, momentum, weight_decay, rho
):  # pragma: no cover - compiled
    """The ``rmsprop`` preconditioner (the public reference code): ``g ← g + λp``,
    ``v ← v + (1−ρ)(g² − v)``, ``s = 1/(√v + 1e-8)``, ``d = g·s + ψ·√(2s/η)·ξ``; then
    momentum and ``p ← p − η·buf`` as above."""
    w = np.float32(1.0 - rho)
    lr32, mom, wd = np.float32(lr), np.float32(momentum), np.float32(weight_decay)
    zero, tiny, two = np.float32(0.0), np.float32(1e-8), np.float32(2.0)
    for i in range(p.shape[0]):
        if not active[i]:
            continue
        ps = np.float32(psi[i])
        for j in range(p.shape[1]):
            gj = g[i, j] + wd * p[i, j]
            vj = var[i, j] + w * (gj * gj - var[i, j])
            var[i, j] = vj
            scale = np.float32(1.0) / (np.sqrt(vj) + tiny)
            d = gj * scale
            if ps != zero:
                d = d + ps * np.sqrt(two * scale / lr32) * noise[i, j]
            if mom != zero:
                d = buf[i, j] * mom + d
                buf[i, j] = d
            p[i, j] = p[i, j] - lr32 * d


_loaded = False


def load() -> None:
    """Compile every kernel (or load it from Numba's cache) for the argument types the
    optimisers pass, once per process: about half a second, spent when an optimiser is made
    rather than in a population's first update."""
    global _loaded
    if _loaded:
        return
    a = np.zeros((2, 2), dtype=np.float32)  # a (P, n) parameter, state, gradient or noise
    off = np.zeros(2, dtype=np.bool_)  # every member skipped: nothing is written
    corrections, psi = np.ones(2), np.zeros(2, dtype=np.float32)
    hyper = (1e-3, 0.9, 0.0, 0.99)
    adam_step(a, a, a, a, off, 1e-3, 0.9, 0.999, 1e-8, corrections, corrections)
    sgld_moments_step(a, a, a, a, a, a, psi, off, *hyper)
    sgld_rmsprop_step(a, a, a, a, a, psi, off, *hyper)
    _loaded = True
