"""A population's gradient step, one compiled pass per member (Numba), for float32 updates.

One gradient iteration of Algorithm 1 for one member is 20 to 34 products of
``N × 128 × 128`` and some forty elementwise operations between them. A DDPG member has 20:
the targets 4, the critic's loss and its backward 6, and the players' objective and its
backward through critic and players 10. An AR-DDPG or NR-MDP member has 28 with its
adversary, and a PR-MDP member 34 with its two critic passes. These are counted by
``benchmarks/population_bound.py``. As torch operations each is dispatched on its own, which at
``N = 128`` costs about as much again as the products. These kernels run a member's
gradients as one compiled call each: every product is a BLAS call (``np.dot`` compiled by
Numba calls SciPy's BLAS, on one thread: :data:`skyshield.mlp_kernels.one_blas_thread`) and
the bias, ReLU, tanh and their backward passes are loops between them.

Two kernels per step, because the players' objective uses the critic *after* its Adam step:

* :func:`critic_gradient` (eqs D6, D7): the targets ``y = r + γ(1−d)·Q'(s', a')`` with
  ``a' = (1−α)μ'(s') + αν'(s')`` (PR-MDP: ``(1−α)Q'(s', μ'(s')) + αQ'(s', ν'(s'))``), then
  ``∇_φ mean (Q_φ(s, a) − y)²``;
* :func:`player_gradients` (eq D8): ``J = Q(s, (1−α)μ(s) + αν(s))`` (PR-MDP:
  ``(1−α)Q(s, μ(s)) + αQ(s, ν(s))``), the agent's gradient of ``−J`` and the adversary's of
  ``J``; for a constrained member the same of the Lagrangian ``(J − λ J_c) / (1 + λ)``, the
  cost critic's action gradient combined with the critic's before one backward pass through
  the players.

A constrained member's cost critic takes :func:`critic_gradient` a second time, with the
costs in place of the rewards.

Each member is computed by itself, in the same order of operations whatever the population,
so a member of a population gets exactly the gradients it would get alone (and inactive
members cost nothing). The results equal autograd's to float32 rounding (tested), not bit for
bit: the products come from another BLAS, and the sums run in another order.
With several torch threads (:func:`threads`) the members are spread over them, each member
still computed by one thread (Numba ``prange``), so the results are bit for bit the serial
loop's (tested).

A third kernel, :func:`fgsm_observations`, computes AdvDDPG's perturbed observations while
acting (the gradient ``∇_z Q(z, μ(z))``, the candidate observations and their Q values), one
pass per AdvDDPG member, on the same networks.

The networks are the populations' flat ``(P, total)`` parameter arrays (NumPy views of
:attr:`skyshield.agents.stacked.StackedMLP.flat`) and their layer widths; layer ``l`` of
member ``p`` is ``W`` ``(in, out)`` then ``b`` ``(out,)`` in row ``p``.
"""

from __future__ import annotations

import numba
import numpy as np
import torch
from numba import njit, prange

from skyshield.mlp_kernels import affine, one_blas_thread, relu_backward

__all__ = ["critic_gradient", "fgsm_observations", "load", "player_gradients", "threads"]


def threads(members: int) -> int:
    """Threads a step's kernels use: torch's thread count (``TrainConfig.torch_threads``),
    at most one per member and at most Numba's."""
    most = numba.config.NUMBA_NUM_THREADS  # type: ignore[attr-defined]
    return max(1, min(torch.get_num_threads(), members, most))


def _drive(serial, parallel, members: np.ndarray):
    """The serial loop over ``members``, or the parallel one (members spread over
    :func:`threads` threads: each member is still computed by itself, by one thread, so the
    results do not depend on the threads)."""
    count = threads(len(members))
    if count == 1:
        return serial
    numba.set_num_threads(count)
    return parallel


@njit(cache=True, nogil=True, error_model="numpy")
def _layer(flat, widths, p, layer):  # pragma: no cover - compiled
    """Views of member ``p``'s layer ``layer``: ``W`` ``(in, out)`` and ``b`` ``(out,)``."""
    offset = 0
    for k in range(layer):
        offset += (widths[k] + 1) * widths[k + 1]
    n_in, n_out = widths[layer], widths[layer + 1]
    w = flat[p, offset : offset + n_in * n_out].reshape((n_in, n_out))
    b = flat[p, offset + n_in * n_out : offset + (n_in + 1) * n_out]
    return w, b


@njit(cache=True, nogil=True, error_model="numpy")
def _forward(flat, widths, p, x, squash, inputs):  # pragma: no cover - compiled
    """Member ``p``'s MLP on rows ``x``: ``Linear → ReLU`` per hidden layer, then ``Linear``
    (→ tanh if ``squash``). Each layer's input is appended to ``inputs`` (for the backward
    pass; pass a list holding one dummy to keep nothing)."""
    last = len(widths) - 2
    for layer in range(last + 1):
        w, b = _layer(flat, widths, p, layer)
        inputs.append(x)
        x = affine(x, w, b.reshape((1, b.shape[0])), layer < last)
    if squash:
        for i in range(x.shape[0]):
            for j in range(x.shape[1]):
                x[i, j] = np.tanh(x[i, j])
    return x


@njit(cache=True, nogil=True, error_model="numpy")
def _backward(flat, widths, p, inputs, first, g, grad, weights):  # pragma: no cover - compiled
    """Back through member ``p``'s MLP from ``g``, the gradient at its last layer's output
    (before any tanh), with the layer inputs ``inputs[first:]`` of its forward pass.

    With ``weights`` the layers' gradients are written into row ``p`` of ``grad`` (laid out
    like ``flat``) and nothing is returned past the first layer (its input gradient is not
    needed: returns the first layer's output gradient); without, returns the gradient with
    respect to the MLP's input."""
    last = len(widths) - 2
    for layer in range(last, -1, -1):
        x = inputs[first + layer]
        w, _ = _layer(flat, widths, p, layer)
        if weights:
            gw, gb = _layer(grad, widths, p, layer)
            np.dot(x.T, g, gw)
            for j in range(g.shape[1]):
                total = np.float32(0.0)
                for i in range(g.shape[0]):
                    total += g[i, j]
                gb[j] = total
            if layer == 0:
                break
        g = np.dot(g, w.T)
        if layer > 0:  # through the ReLU whose output is this layer's input
            relu_backward(g, x)
    return g


@njit(cache=True, nogil=True, error_model="numpy")
def _joined(z, a):  # pragma: no cover - compiled
    """The critic's input ``[z, a]`` ``(N, obs + act)``."""
    n, d = z.shape
    x = np.empty((n, d + a.shape[1]), dtype=np.float32)
    x[:, :d] = z
    x[:, d:] = a
    return x


@njit(cache=True, nogil=True, error_model="numpy")
def _kept():  # pragma: no cover - compiled
    """An empty list of layer inputs (its type fixed by a dummy first entry)."""
    return [np.empty((0, 0), dtype=np.float32)]


@njit(cache=True, nogil=True, error_model="numpy")
def _critic_member(
    p, critic, critic_target, actor_target, adversary_target, actor_widths, critic_widths,
    z, actions, rewards, z_next, terminated, alpha, probabilistic, has_adversary, gamma,
    grad, losses,
):  # pragma: no cover - compiled  # fmt: skip
    """Member ``p``'s critic gradient and loss (see :func:`critic_gradient`)."""
    n = z.shape[1]
    a, keep = alpha[p], np.float32(1.0) - alpha[p]
    none = _kept()
    mu = _forward(actor_target, actor_widths, p, z_next[p], True, none)
    if has_adversary[p]:
        nu = _forward(adversary_target, actor_widths, p, z_next[p], True, none)
    else:
        nu = np.zeros_like(mu)
    if probabilistic[p]:
        q_mu = _forward(critic_target, critic_widths, p, _joined(z_next[p], mu), False, none)
        q_nu = _forward(critic_target, critic_widths, p, _joined(z_next[p], nu), False, none)
        q_next = keep * q_mu[:, 0] + a * q_nu[:, 0]
    else:
        inputs = _joined(z_next[p], keep * mu + a * nu)
        q_next = _forward(critic_target, critic_widths, p, inputs, False, none)[:, 0]
    y = rewards[p] + np.float32(gamma) * (np.float32(1.0) - terminated[p]) * q_next
    kept = _kept()
    q = _forward(critic, critic_widths, p, _joined(z[p], actions[p]), False, kept)
    g = np.empty((n, 1), dtype=np.float32)
    total = np.float32(0.0)
    for i in range(n):
        diff = q[i, 0] - y[i]
        total += diff * diff
        g[i, 0] = np.float32(2.0) * diff / np.float32(n)
    losses[p] = total / np.float32(n)
    _backward(critic, critic_widths, p, kept, 1, g, grad, True)


@njit(cache=True, nogil=True, error_model="numpy")
def _critic_serial(members, *args):  # pragma: no cover - compiled
    for p in members:
        _critic_member(p, *args)


@njit(cache=True, nogil=True, error_model="numpy", parallel=True)
def _critic_parallel(members, *args):  # pragma: no cover - compiled
    for i in prange(members.shape[0]):
        _critic_member(members[i], *args)


def critic_gradient(
    critic, critic_target, actor_target, adversary_target, actor_widths, critic_widths,
    z, actions, rewards, z_next, terminated, members, alpha, probabilistic, has_adversary,
    gamma, grad, losses,
) -> None:  # fmt: skip
    """Rows ``members`` of ``grad`` ← ``∇_φ mean_i (Q_φ(s_i, a_i) − y_i)²`` (eqs D6, D7) and
    ``losses[p]`` ← the loss: networks as flat ``(P, total)`` float32 arrays, the batch as
    ``(P, N, ·)`` float32 arrays (normalised states), ``alpha`` float32 ``(P,)``,
    ``probabilistic`` and ``has_adversary`` bool ``(P,)``."""
    with one_blas_thread:
        _drive(_critic_serial, _critic_parallel, members)(
            members, critic, critic_target, actor_target, adversary_target, actor_widths,
            critic_widths, z, actions, rewards, z_next, terminated, alpha, probabilistic,
            has_adversary, gamma, grad, losses,
        )  # fmt: skip


@njit(cache=True, nogil=True, error_model="numpy")
def _action_gradient(critic, critic_widths, p, z, action, scale):  # pragma: no cover - compiled
    """``scale · ∂Q_p(z, a)/∂a`` ``(N, act)`` per row (``scale`` the weight of each row's Q
    in the objective)."""
    kept = _kept()
    q = _forward(critic, critic_widths, p, _joined(z, action), False, kept)
    g = np.full((q.shape[0], 1), scale, dtype=np.float32)
    g_in = _backward(critic, critic_widths, p, kept, 1, g, critic, False)
    return q, np.ascontiguousarray(g_in[:, z.shape[1] :])


@njit(cache=True, nogil=True, error_model="numpy")
def _objective(
    critic, critic_widths, p, z, mu, nu, a, keep, probabilistic, inv_n
):  # pragma: no cover - compiled
    """``J`` on ``critic`` and its gradients with respect to the agent's and the adversary's
    actions ``(N, act)`` each (mixed members: one critic pass at the mixed action; PR-MDP:
    one at each player's action)."""
    n = z.shape[0]
    j = np.float32(0.0)
    if probabilistic:
        q_mu, g_mu = _action_gradient(critic, critic_widths, p, z, mu, keep * inv_n)
        q_nu, g_nu = _action_gradient(critic, critic_widths, p, z, nu, a * inv_n)
        for i in range(n):
            j += keep * q_mu[i, 0] + a * q_nu[i, 0]
    else:
        q, g = _action_gradient(critic, critic_widths, p, z, keep * mu + a * nu, inv_n)
        g_mu, g_nu = keep * g, a * g
        for i in range(n):
            j += q[i, 0]
    return j * inv_n, g_mu, g_nu


@njit(cache=True, nogil=True, error_model="numpy")
def _player_member(
    p, critic, actor, adversary, actor_widths, critic_widths, z, alpha, probabilistic,
    has_adversary, actor_grad, adversary_grad, objectives, cost_critic, cost_widths, lam,
    cost_objectives,
):  # pragma: no cover - compiled  # fmt: skip
    """Member ``p``'s players' gradients and objective (see :func:`player_gradients`)."""
    n = z.shape[1]
    inv_n = np.float32(1.0) / np.float32(n)
    a, keep = alpha[p], np.float32(1.0) - alpha[p]
    mu_in = _kept()
    mu = _forward(actor, actor_widths, p, z[p], True, mu_in)
    nu_in = _kept()
    if has_adversary[p]:
        nu = _forward(adversary, actor_widths, p, z[p], True, nu_in)
    else:
        nu = np.zeros_like(mu)
    j, g_mu, g_nu = _objective(
        critic, critic_widths, p, z[p], mu, nu, a, keep, probabilistic[p], inv_n
    )
    if cost_critic.shape[0] > 0:  # the Lagrangian (J − λ J_c) / (1 + λ)
        jc, gc_mu, gc_nu = _objective(
            cost_critic, cost_widths, p, z[p], mu, nu, a, keep, probabilistic[p], inv_n
        )
        scale = np.float32(1.0) / (np.float32(1.0) + lam[p])
        g_mu = (g_mu - lam[p] * gc_mu) * scale
        g_nu = (g_nu - lam[p] * gc_nu) * scale
        j = (j - lam[p] * jc) * scale
        cost_objectives[p] = jc
    objectives[p] = j
    # The agent descends −J (eq D9), through tanh; the adversary descends J (eq D10).
    for i in range(n):
        for k in range(mu.shape[1]):
            g_mu[i, k] = -g_mu[i, k] * (np.float32(1.0) - mu[i, k] * mu[i, k])
            g_nu[i, k] = g_nu[i, k] * (np.float32(1.0) - nu[i, k] * nu[i, k])
    _backward(actor, actor_widths, p, mu_in, 1, g_mu, actor_grad, True)
    if has_adversary[p]:
        _backward(adversary, actor_widths, p, nu_in, 1, g_nu, adversary_grad, True)


@njit(cache=True, nogil=True, error_model="numpy")
def _player_serial(members, *args):  # pragma: no cover - compiled
    for p in members:
        _player_member(p, *args)


@njit(cache=True, nogil=True, error_model="numpy", parallel=True)
def _player_parallel(members, *args):  # pragma: no cover - compiled
    for i in prange(members.shape[0]):
        _player_member(members[i], *args)


def player_gradients(
    critic, actor, adversary, actor_widths, critic_widths, z, members, alpha, probabilistic,
    has_adversary, actor_grad, adversary_grad, objectives, cost_critic=None, cost_widths=None,
    lam=None, cost_objectives=None,
) -> None:  # fmt: skip
    """Rows ``members`` of ``actor_grad`` ← ``∇_θ(−J)`` and of ``adversary_grad`` ←
    ``∇_ω J`` (members with an adversary), ``objectives[p]`` ← ``J`` (eq D8; arrays as in
    :func:`critic_gradient`). With a ``cost_critic`` (flat ``(P, total)``, its widths), the
    multipliers ``lam`` (float32 ``(P,)``) and ``cost_objectives``: the same for
    ``(J − λ J_c) / (1 + λ)``, and ``cost_objectives[p]`` ← ``J_c``."""
    if cost_critic is None:
        cost_critic, cost_widths = _NO_COST, critic_widths
        lam, cost_objectives = objectives, objectives  # never read nor written
    with one_blas_thread:
        _drive(_player_serial, _player_parallel, members)(
            members, critic, actor, adversary, actor_widths, critic_widths, z, alpha,
            probabilistic, has_adversary, actor_grad, adversary_grad, objectives, cost_critic,
            cost_widths, lam, cost_objectives,
        )  # fmt: skip


#: The cost critic of a member without a constraint: no rows.
_NO_COST = np.zeros((0, 2), dtype=np.float32)


@njit(cache=True, nogil=True, error_model="numpy")
def _fgsm_serial(
    members, critic, actor, actor_widths, critic_widths, z, sizes, out
):  # pragma: no cover - compiled
    """AdvDDPG's FGSM observations for ``members`` (see :func:`fgsm_observations`)."""
    e, n = z.shape[1], z.shape[2]
    tries = sizes.shape[1]
    for k in range(members.shape[0]):
        p = members[k]
        action_in = _kept()
        action = _forward(actor, actor_widths, p, z[p], True, action_in)
        _, g = _action_gradient(critic, critic_widths, p, z[p], action, np.float32(1.0))
        for i in range(e):
            for j in range(action.shape[1]):
                g[i, j] = g[i, j] * (np.float32(1.0) - action[i, j] * action[i, j])
        direction = np.sign(_backward(actor, actor_widths, p, action_in, 1, g, actor, False))
        # Candidate t of env i is row t·e + i; the critic sees the true state in every row.
        candidates = np.empty((tries * e, n), dtype=np.float32)
        states = np.empty((tries * e, n), dtype=np.float32)
        for t in range(tries):
            for i in range(e):
                for j in range(n):
                    candidates[t * e + i, j] = z[p, i, j] - sizes[k, t, i] * direction[i, j]
                    states[t * e + i, j] = z[p, i, j]
        tried = _forward(actor, actor_widths, p, candidates, True, _kept())
        q = _forward(critic, critic_widths, p, _joined(states, tried), False, _kept())
        for i in range(e):
            best = 0
            for t in range(1, tries):
                if q[t * e + i, 0] < q[best * e + i, 0]:  # ties keep the earlier candidate
                    best = t
            out[p, i] = candidates[best * e + i]


def fgsm_observations(critic, actor, actor_widths, critic_widths, z, members, sizes):
    """AdvDDPG's FGSM observations (Pattanaik et al. 2018) of the acting members ``members``:
    ``z − size·sign ∇_z Q(z, μ(z))`` for each step size of ``sizes`` ``(k, T, E)`` (the
    first 0, the clean observation) and the candidate of lowest ``Q(s, μ(·))``, the critic
    seeing the true state ``z``; the other members' rows of ``z`` ``(P, E, n)`` are kept.
    One compiled pass per member over the flat networks (arrays as in
    :func:`critic_gradient`); :meth:`skyshield.agents.population.Population.perturb_observations`
    is the reference."""
    out = z.copy()
    with one_blas_thread:
        _fgsm_serial(members, critic, actor, actor_widths, critic_widths, z, sizes, out)
    return out


_loaded: set[bool] = set()


def load(parallel: bool = False) -> None:
    """Compile the serial kernels (``parallel``: the parallel ones) or load them from
    Numba's cache, for the argument types a population passes, once per process: when a
    float32 population is made rather than in its first update (10–25 s the first time on a
    machine, then about half a second)."""
    if parallel in _loaded:
        return
    flat = np.zeros((1, 2), dtype=np.float32)
    widths = np.array([1, 1], dtype=np.int64)
    rows3, rows2 = np.zeros((1, 1, 1), dtype=np.float32), np.zeros((1, 1), dtype=np.float32)
    nobody = np.zeros(0, dtype=np.int64)  # no member: nothing is computed or written
    flags = (np.zeros(1, dtype=np.float32), np.zeros(1, dtype=np.bool_), np.zeros(1, np.bool_))
    losses = np.zeros(1, dtype=np.float32)
    critic = _critic_parallel if parallel else _critic_serial
    players = _player_parallel if parallel else _player_serial
    critic(
        nobody, flat, flat, flat, flat, widths, widths, rows3, rows3, rows2, rows3, rows2,
        *flags, 0.99, flat, losses,
    )  # fmt: skip
    players(
        nobody, flat, flat, flat, widths, widths, rows3, *flags, flat, flat, losses, flat,
        widths, losses, losses,
    )  # fmt: skip
    _fgsm_serial(nobody, flat, flat, widths, widths, rows3, rows3, rows3)
    _loaded.add(parallel)
