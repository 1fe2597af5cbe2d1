"""Small batches through stacked SkyShield MLPs, each pass one compiled function (Numba).

A decision of the online meta-policy differentiates the DDPG reference ten times on a window
of 32 states (Frank–Wolfe, Algorithm 2) and then evaluates seven actor–critic pairs on them
(eqs 15–17). At that size a torch operation's dispatch costs as much as its arithmetic: one
gradient is some 35 operations of a few microseconds each around eight 32 × 128 × 128
products. These kernels run a whole gradient, a whole signed-gradient attack (Frank–Wolfe's
or PGD's iterations with the update of δ between them), or a whole set of values, as one
compiled call: each product is a BLAS call (NumPy's ``np.dot`` compiled by Numba calls SciPy's
BLAS) and the bias, ReLU, tanh and their backward passes are loops between them.

A network is three tuples of float32 C-contiguous arrays, one entry per layer: ``W``
``(S, out, in)``, ``Wᵀ`` ``(S, in, out)`` and ``b`` ``(S, 1, out)``, slot ``s`` one MLP
(:func:`skyshield.networks.stack_layers`, :func:`as_arrays`). The gradient takes a batch of
rows grouped by target (:func:`groups`: a switching policy's rows, each through the member
acting on it), so that each group's products have as many rows as the group, without
padding. The results equal the torch passes' to float32 rounding (tested), not bit for bit:
the products come from another BLAS.

BLAS runs on one thread inside the kernels (:data:`one_blas_thread`): OpenBLAS splits a
product of 64 rows over every core, which made it slower here, and it would oversubscribe the
one-process-per-core jobs. On one thread the kernels beat torch at every batch size measured
(1 to 1024 rows); a caller whose torch has several threads keeps torch for batches above
:data:`MAX_ROWS` rows (:func:`applies`).
"""

from __future__ import annotations

import contextlib
import contextvars
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import torch
from numba import njit

#: Rows (over all slots or groups) up to which the kernels serve whatever torch's threads.
MAX_ROWS = 512

_ENABLED: contextvars.ContextVar[bool] = contextvars.ContextVar("mlp_kernels", default=True)


def enabled() -> bool:
    """Whether the kernels serve at all (False inside :func:`disabled`)."""
    return _ENABLED.get()


def applies(rows: int) -> bool:
    """Whether a pass over ``rows`` rows takes the kernels: always where torch runs on one
    thread (every SkyShield job), and up to :data:`MAX_ROWS` rows otherwise (beyond that
    torch's threads share a large batch's products); never inside :func:`disabled`."""
    return _ENABLED.get() and (rows <= MAX_ROWS or torch.get_num_threads() == 1)


@contextlib.contextmanager
def disabled() -> Iterator[None]:
    """Within the block, the callers take their torch passes (the kernels' reference: the
    tests and benchmarks compare the two)."""
    token = _ENABLED.set(False)
    try:
        yield
    finally:
        _ENABLED.reset(token)


#: A network: the per-layer tuples ``(W…)``, ``(Wᵀ…)``, ``(b…)``.
Arrays = tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...], tuple[np.ndarray, ...]]


def as_arrays(layers: Sequence[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]) -> Arrays:
    """Stacked torch layers ``(W (S, out, in), Wᵀ (S, in, out), b)`` as the kernels' arrays
    (``b`` of any shape with ``S·out`` elements): views of contiguous float32 tensors,
    copies of any other."""

    def array(t: torch.Tensor) -> np.ndarray:
        return np.ascontiguousarray(t.detach().numpy(), dtype=np.float32)

    ws, wts, bs = [], [], []
    for w, wt, b in layers:
        ws.append(array(w))
        wts.append(array(wt))
        bs.append(array(b).reshape(w.shape[0], 1, w.shape[1]))
    return tuple(ws), tuple(wts), tuple(bs)


class _OneBlasThread:
    """See :data:`one_blas_thread`. Re-entrant: only the outermost block sets and restores
    (an attack enters it once, and each of its gradient calls again, at no cost)."""

    def __init__(self) -> None:
        self.libraries: list | None = None
        self.depth = 0
        self.changed: list = []

    def __enter__(self) -> None:
        self.depth += 1
        if self.depth > 1:
            return
        if self.libraries is None:
            from threadpoolctl import ThreadpoolController

            self.libraries = ThreadpoolController().select(user_api="blas").lib_controllers
        for lib in self.libraries:
            threads = lib.get_num_threads()
            if threads is not None and threads != 1:
                lib.set_num_threads(1)
                self.changed.append((lib, threads))

    def __exit__(self, *exc: object) -> None:
        self.depth -= 1
        if self.depth == 0:
            for lib, threads in self.changed:
                lib.set_num_threads(threads)
            self.changed = []


#: ``with one_blas_thread:`` every BLAS library of the process (the one Numba calls
#: included) runs on one thread; their thread counts are restored after the block
#: (threadpoolctl).
one_blas_thread = _OneBlasThread()


@njit(cache=True, nogil=True, error_model="numpy")
def affine(x, wt, b, relu):  # pragma: no cover - compiled
    """``x Wᵀ + b`` for one slot (``wt`` ``(in, out)``, ``b`` ``(1, out)``), ReLU'd if
    ``relu`` (also the layer of :mod:`skyshield.agents.update_kernels`)."""
    y = np.dot(x, wt)
    for i in range(y.shape[0]):
        for j in range(y.shape[1]):
            y[i, j] += b[0, j]
    if relu:
        for i in range(y.shape[0]):
            for j in range(y.shape[1]):
                y[i, j] = max(y[i, j], np.float32(0.0))
    return y


@njit(cache=True, nogil=True, error_model="numpy")
def _forward(wts, bs, s, x, squash):  # pragma: no cover - compiled
    """Slot ``s`` of a stacked MLP on rows ``x``: ReLU hidden layers, a linear (or, if
    ``squash``, tanh) output."""
    for layer in range(len(wts) - 1):
        x = affine(x, wts[layer][s], bs[layer][s], True)
    y = affine(x, wts[-1][s], bs[-1][s], False)
    if squash:
        for i in range(y.shape[0]):
            for j in range(y.shape[1]):
                y[i, j] = np.tanh(y[i, j])
    return y


@njit(cache=True, nogil=True, error_model="numpy")
def relu_backward(g, activation):  # pragma: no cover - compiled
    """ReLU's backward in place: ``g`` where the ReLU output ``activation`` is positive."""
    for i in range(g.shape[0]):
        for j in range(g.shape[1]):
            if activation[i, j] <= 0:
                g[i, j] = 0.0


@njit(cache=True, nogil=True, error_model="numpy")
def _actor_loss_gradient(
    aw, awt, ab, cw, cwt, cb, z, delta, rows, bounds, targets, out
):  # pragma: no cover - compiled
    """``out[r] = ∇_δ [−Q_s(z_r, μ_s(z_r + δ_r))]`` for the rows ``r`` of each group, ``s``
    the group's target (see :func:`actor_loss_gradient`)."""
    n_obs = z.shape[1]
    width = cwt[0].shape[1]
    for group in range(targets.shape[0]):
        s, first = targets[group], bounds[group]
        count = bounds[group + 1] - first
        if count == 0:
            continue
        x = np.empty((count, n_obs), dtype=np.float32)  # z + δ
        inputs = np.empty((count, width), dtype=np.float32)  # [z, μ(z + δ)]
        for i in range(count):
            r = rows[first + i]
            for j in range(n_obs):
                x[i, j] = z[r, j] + delta[r, j]
                inputs[i, j] = z[r, j]  # the critic sees the true state
        actor_hidden = []
        for layer in range(len(awt) - 1):
            x = affine(x, awt[layer][s], ab[layer][s], True)
            actor_hidden.append(x)
        action = affine(x, awt[-1][s], ab[-1][s], False)
        for i in range(count):
            for j in range(action.shape[1]):
                action[i, j] = np.tanh(action[i, j])
                inputs[i, n_obs + j] = action[i, j]
        h = inputs
        hidden = []
        for layer in range(len(cwt) - 1):
            h = affine(h, cwt[layer][s], cb[layer][s], True)
            hidden.append(h)
        # Backward: ∂Q/∂(last hidden) is the output layer's weight row, then down the chain.
        last = cw[-1][s]
        g = np.empty_like(h)
        for i in range(count):
            for j in range(g.shape[1]):
                g[i, j] = last[0, j] if h[i, j] > 0 else np.float32(0.0)
        for layer in range(len(hidden) - 1, 0, -1):
            g = np.dot(g, cw[layer][s])
            relu_backward(g, hidden[layer - 1])
        g_inputs = np.dot(g, cw[0][s])  # ∂Q/∂[z, a]; its action part, negated, is −∂Q/∂a
        g = np.empty_like(action)
        for i in range(count):
            for j in range(g.shape[1]):
                # −∂Q/∂a, then through tanh
                g[i, j] = -g_inputs[i, n_obs + j] * (np.float32(1.0) - action[i, j] ** 2)
        for layer in range(len(aw) - 1, -1, -1):
            g = np.dot(g, aw[layer][s])
            if layer > 0:
                relu_backward(g, actor_hidden[layer - 1])
        for i in range(count):
            out[rows[first + i]] = g[i]


#: Rows grouped by target: ``(rows, bounds, targets)``, group ``g`` is the rows
#: ``rows[bounds[g]:bounds[g + 1]]``, all through target ``targets[g]``.
Groups = tuple[np.ndarray, np.ndarray, np.ndarray]


def one_group(rows: int) -> Groups:
    """Every one of ``rows`` rows through target 0."""
    return np.arange(rows), np.array([0, rows]), np.zeros(1, dtype=np.int64)


def groups(index: np.ndarray) -> Groups:
    """Row ``i`` through target ``index[i]``: the rows of each target present, in order."""
    index = np.asarray(index, dtype=np.int64)
    rows = np.argsort(index, kind="stable")
    targets, counts = np.unique(index, return_counts=True)
    return rows, np.concatenate([[0], np.cumsum(counts)]), targets


def actor_loss_gradient(
    actor: Arrays, critic: Arrays, z: np.ndarray, delta: np.ndarray, grouped: Groups
) -> np.ndarray:
    """``∇_δ [−Q_s(z, μ_s(z + δ))]`` ``(B, n)`` of normalised states ``z`` and perturbations
    ``delta``, both ``(B, n)``, each row through the stacked target of its group
    (``grouped``): the true state in the critic, the perturbed one in the actor (the torch
    chain of :func:`skyshield.attacks.gradient_function`). No padding: each group's products
    have as many rows as the group."""
    out = np.empty(delta.shape, dtype=np.float32)
    rows, bounds, targets = (np.asarray(a, dtype=np.int64) for a in grouped)
    with one_blas_thread:
        _actor_loss_gradient(
            *actor,
            *critic,
            np.ascontiguousarray(z, dtype=np.float32),
            np.ascontiguousarray(delta, dtype=np.float32),
            rows,
            bounds,
            targets,
            out,
        )
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def _sign_steps(
    aw, awt, ab, cw, cwt, cb, z, delta, rows, bounds, targets, keep, move, momentum, rest, bound
):  # pragma: no cover - compiled
    """The iterations of :func:`sign_gradient_steps`, ``delta`` updated in place."""
    g = np.empty_like(delta)
    average = np.zeros_like(delta)
    for k in range(keep.shape[0]):
        _actor_loss_gradient(aw, awt, ab, cw, cwt, cb, z, delta, rows, bounds, targets, g)
        for i in range(delta.shape[0]):
            for j in range(delta.shape[1]):
                gradient = g[i, j]
                if momentum != 0:
                    average[i, j] = momentum * average[i, j] + rest * gradient
                    gradient = average[i, j]
                if gradient > 0:
                    sign = np.float32(1.0)
                elif gradient < 0:
                    sign = np.float32(-1.0)
                elif gradient == 0:
                    sign = np.float32(0.0)
                else:
                    sign = gradient  # NaN, as np.sign
                x = delta[i, j] * keep[k] + sign * move[k]
                if x > bound:
                    x = bound
                elif x < -bound:
                    x = -bound
                delta[i, j] = x


def sign_gradient_steps(
    actor: Arrays,
    critic: Arrays,
    z: np.ndarray,
    delta: np.ndarray,
    grouped: Groups,
    keep: np.ndarray,
    move: np.ndarray,
    momentum: float,
    bound: float,
) -> None:
    """A whole signed-gradient attack as one compiled call, ``delta`` (float32, C-contiguous)
    updated in place: the iterations of :func:`skyshield.attacks.gradient.sign_gradient_steps`
    (whose NumPy loop over :func:`actor_loss_gradient` it equals bit for bit, tested), each
    gradient this module's."""
    rows, bounds, targets = (np.asarray(a, dtype=np.int64) for a in grouped)
    with one_blas_thread:
        _sign_steps(
            *actor,
            *critic,
            np.ascontiguousarray(z, dtype=np.float32),
            delta,
            rows,
            bounds,
            targets,
            np.asarray(keep, dtype=np.float32),
            np.asarray(move, dtype=np.float32),
            np.float32(momentum),
            np.float32(1 - momentum),
            np.float32(bound),
        )


@njit(cache=True, nogil=True, error_model="numpy")
def _values(
    actor_t, actor_b, adv_t, adv_b, critic_t, critic_b, mixed, alpha, one_minus_alpha, z, out
):  # pragma: no cover - compiled
    """``out[s] = Q_s(z_s, a_s(z_s))`` (see :func:`values`)."""
    slots, rows, n_obs = z.shape
    inputs = np.empty((rows, critic_t[0].shape[1]), dtype=np.float32)
    for s in range(slots):
        action = _forward(actor_t, actor_b, s, z[s], True)
        for m in range(mixed.shape[0]):
            if mixed[m] == s:
                nu = _forward(adv_t, adv_b, m, z[s], True)
                a, keep = alpha[m], one_minus_alpha[m]
                for i in range(rows):
                    for j in range(action.shape[1]):
                        action[i, j] = keep * action[i, j] + a * nu[i, j]
        inputs[:, :n_obs] = z[s]
        inputs[:, n_obs:] = action
        q = _forward(critic_t, critic_b, s, inputs, False)
        out[s] = q[:, 0]


def values(
    actor: Arrays,
    adversary: Arrays | None,
    critic: Arrays,
    mixed: np.ndarray,
    alpha: np.ndarray,
    z: np.ndarray,
) -> np.ndarray:
    """``Q_s(z_s, a_s(z_s))`` ``(S, N)`` of ``S`` stacked actor–critic pairs on normalised
    states ``z`` ``(S, N, n)``, where ``a_s = μ_s``, except for the slots ``mixed[m]``:
    ``a = (1 − α_m)·μ + α_m·ν_m`` with ``ν_m`` slot ``m`` of the stacked ``adversary``
    (``1 − α`` rounded to float32 from float64, as the agents' ``mixed_action`` does)."""
    out = np.empty(z.shape[:2], dtype=np.float32)
    with one_blas_thread:
        _values(
            *_values_arguments(actor, adversary, critic, mixed, alpha),
            np.ascontiguousarray(z, dtype=np.float32),
            out,
        )
    return out


#: The networks' arguments of ``_values``: the actor's ``Wᵀ`` and ``b``, the adversary's, the
#: critic's, then ``mixed``, ``α`` and ``1 − α``.
ValuesArguments = tuple[Any, Any, Any, Any, Any, Any, Any, Any, Any]


def _values_arguments(
    actor: Arrays, adversary: Arrays | None, critic: Arrays, mixed: np.ndarray, alpha: np.ndarray
) -> ValuesArguments:
    """The stacked networks of :func:`values` as ``_values`` takes them (without an
    adversary, the actor's arrays stand in and no slot mixes)."""
    if adversary is None:
        adversary, mixed = actor, np.zeros(0, dtype=np.int64)
    alpha = np.asarray(alpha, dtype=np.float64)
    return (
        actor[1],
        actor[2],
        adversary[1],
        adversary[2],
        critic[1],
        critic[2],
        np.asarray(mixed, dtype=np.int64),
        alpha.astype(np.float32),
        (1.0 - alpha).astype(np.float32),
    )


@njit(cache=True, nogil=True, error_model="numpy")
def _self_induced_values(
    target, obs, delta, keep, move, momentum, rest, slots, normalisers, out
):  # pragma: no cover - compiled
    """The steps of :func:`self_induced_values`, ``delta`` updated in place."""
    aw, awt, ab, cw, cwt, cb, target_mean, target_std, target_clip = target
    actor_t, actor_b, adv_t, adv_b, critic_t, critic_b, mixed, alpha, one_minus_alpha = slots
    mean, std, clip = normalisers
    rows, n_obs = obs.shape
    z = np.empty((rows, n_obs), dtype=np.float32)
    for i in range(rows):
        for j in range(n_obs):
            x = (np.float32(obs[i, j]) - target_mean[j]) / target_std[j]
            z[i, j] = min(max(x, -target_clip), target_clip)
    # One group: every row through the target (slot 0 of its stack of one).
    every_row, bounds, first = np.arange(rows), np.array([0, rows]), np.zeros(1, np.int64)
    unbounded = np.float32(np.inf)
    _sign_steps(
        aw,
        awt,
        ab,
        cw,
        cwt,
        cb,
        z,
        delta,
        every_row,
        bounds,
        first,
        keep,
        move,
        momentum,
        rest,
        unbounded,
    )
    zs = np.empty((mean.shape[0], rows, n_obs), dtype=np.float32)
    for s in range(mean.shape[0]):
        for i in range(rows):
            for j in range(n_obs):
                raw = obs[i, j]
                if s > 0:  # the adversarial state obs + δ·std, in float64
                    raw += np.float64(delta[i, j] * target_std[j])
                x = (np.float32(raw) - mean[s, 0, j]) / std[s, 0, j]
                zs[s, i, j] = min(max(x, -clip), clip)
    _values(
        actor_t, actor_b, adv_t, adv_b, critic_t, critic_b, mixed, alpha, one_minus_alpha, zs, out
    )


#: The fixed arguments of :func:`self_induced_values` (:func:`self_induced_networks`): the
#: target's, the slots' networks, the slots' normalisers.
SelfInducedNetworks = tuple[tuple[Any, ...], ValuesArguments, tuple[Any, Any, Any]]


def self_induced_networks(
    target: tuple[Arrays, Arrays, np.ndarray, np.ndarray, float],
    slots: tuple[Arrays, Arrays | None, Arrays, np.ndarray, np.ndarray],
    normalisers: tuple[np.ndarray, np.ndarray, float],
) -> SelfInducedNetworks:
    """The networks and normalisers of :func:`self_induced_values`, converted once.

    ``target`` is the attacked pair and its normaliser, ``(actor, critic, mean, std, clip)``;
    ``slots`` the stacked ``(actor, adversary, critic, mixed, alpha)`` of :func:`values`;
    ``normalisers`` the slots' ``(mean (S, 1, n), std, clip)``."""
    actor, critic, target_mean, target_std, target_clip = target
    mean, std, clip = normalisers
    return (
        (
            *actor,
            *critic,
            np.ascontiguousarray(target_mean, dtype=np.float32),
            np.ascontiguousarray(target_std, dtype=np.float32),
            np.float32(target_clip),
        ),
        _values_arguments(*slots),
        (
            np.ascontiguousarray(mean, dtype=np.float32),
            np.ascontiguousarray(std, dtype=np.float32),
            np.float32(clip),
        ),
    )


def self_induced_values(
    networks: SelfInducedNetworks,
    obs: np.ndarray,
    start: np.ndarray,
    keep: np.ndarray,
    move: np.ndarray,
    momentum: float,
) -> np.ndarray:
    """A signed-gradient attack without bound (Frank–Wolfe, Algorithm 2) on raw states
    ``obs`` ``(N, n)`` (float64), then the values of ``S`` slots (eqs 15–17): slot 0 on
    ``obs``, the others on the adversarial states; ``(S, N)`` float32, in one compiled call.

    ``networks`` comes from :func:`self_induced_networks`; ``start`` is δ₀ (float32), and
    ``keep``, ``move`` (float32) and ``momentum`` the iterations of
    :func:`sign_gradient_steps`.

    Bit for bit the composition it replaces (tested): normalising ``obs`` as the target does,
    the attack's iterations (:func:`sign_gradient_steps`), the adversarial raw states ``obs +
    δ·std`` (float32 product, float64 sum, as
    :func:`skyshield.attacks.base.normalised_delta_to_raw`), each slot's normalisation
    (:func:`skyshield.agents.normalizer.standardize`) and :func:`values`. At a decision's 32
    states the two dozen torch and NumPy operations between those passes cost a tenth of
    the decision.
    """
    target, slots, normalisers = networks
    out = np.empty((normalisers[0].shape[0], obs.shape[0]), dtype=np.float32)
    delta = np.array(start, dtype=np.float32, order="C")
    with one_blas_thread:
        _self_induced_values(
            target,
            np.ascontiguousarray(obs, dtype=np.float64),
            delta,
            np.asarray(keep, dtype=np.float32),
            np.asarray(move, dtype=np.float32),
            np.float32(momentum),
            np.float32(1 - momentum),
            slots,
            normalisers,
            out,
        )
    return out
