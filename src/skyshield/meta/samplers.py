"""Bandit samplers over the ensemble's arms, one interface: ``select``, ``update``, ``reset``.

(Their names, :func:`make_sampler` and :func:`sampler_from_state` are in
:mod:`skyshield.meta.registry`.)

Rewards are Bernoulli (0/1) or in [0, 1]. Every sampler owns its ``numpy.random.Generator``
and breaks ties uniformly at random with it.

* ``dts`` — discounted Thompson sampling (Algorithm 3; Raj and Kalyani 2017): after every play
  *every* arm's ``S, F`` is multiplied by the discount γ and the outcome added to the played
  arm; arms are sampled from ``Beta(S + a0, F + b0)`` (the prior is added at sampling time
  and never discounted).
* ``ts`` — Thompson sampling (the same with γ = 1).
* ``ucb`` — UCB1 (Auer et al. 2002): every arm once, then ``x̄ + √(2 ln t / n)``.
* ``epsilon-greedy`` — with probability ε a uniformly random arm among all K, otherwise
  the best empirical mean.
* ``discounted-ucb`` — D-UCB (Garivier & Moulines 2011): discounted counts and sums,
  ``x̄_γ + 2√(ξ ln n_γ / N_γ)``.
* ``sliding-window-ucb`` — SW-UCB: the statistics of the last ``window`` plays,
  ``x̄ + √(ξ ln min(t, window) / N)``; its saved state is the window itself.
* ``random`` — uniform random switching.
"""

from __future__ import annotations

import inspect
import math
from collections import deque
from typing import Any

import numpy as np

from skyshield.errors import ConfigError


class Sampler:
    """Base class. ``num_arms`` arms, own generator from ``seed``.

    A subclass sets ``name`` (its registry key) and ``label`` (how tables name it); its own
    keyword parameters, with their defaults, follow ``num_arms`` and ``seed`` in
    ``__init__`` (:meth:`parameters` lists them).
    """

    name = "sampler"
    label = "sampler"

    def __init__(self, num_arms: int, seed: int = 0) -> None:
        if num_arms < 1:
            raise ConfigError(f"a sampler needs at least one arm, got {num_arms}")
        self.num_arms = int(num_arms)
        self.seed = int(seed)
        self.reset()

    def reset(self) -> None:
        """Forget everything; the generator restarts from the seed."""
        self.rng = np.random.default_rng(self.seed)
        self.t = 0
        self._reset_state()

    @classmethod
    def parameters(cls) -> tuple[str, ...]:
        """The keyword parameters of this sampler (besides ``num_arms`` and ``seed``)."""
        names = list(inspect.signature(cls.__init__).parameters)
        return tuple(n for n in names if n not in ("self", "num_arms", "seed"))

    def _reset_state(self) -> None:
        raise NotImplementedError

    def select(self) -> int:
        raise NotImplementedError

    def update(self, arm: int, reward: float) -> None:
        if not 0 <= arm < self.num_arms:
            raise ValueError(f"arm {arm} out of range")
        if not (math.isfinite(reward) and 0.0 <= reward <= 1.0):
            raise ValueError(f"rewards must lie in [0, 1], got {reward}")
        self.t += 1
        self._update(int(arm), float(reward))

    def _update(self, arm: int, reward: float) -> None:
        raise NotImplementedError

    def _argmax(self, scores: np.ndarray) -> int:
        best = np.flatnonzero(scores == scores.max())
        return int(best[0] if best.size == 1 else self.rng.choice(best))

    def state(self) -> dict[str, Any]:
        """JSON-ready parameters and statistics (``from_state`` rebuilds the sampler)."""
        return {
            "name": self.name,
            "num_arms": self.num_arms,
            "seed": self.seed,
            "params": self.params(),
            "stats": self.stats(),
            "t": self.t,
        }

    def params(self) -> dict[str, Any]:
        return {}

    def stats(self) -> dict[str, list[float]]:
        return {}

    def load_stats(self, stats: dict[str, list[float]]) -> None:
        """Restore :meth:`stats` (ValueError for an unknown key, a wrong shape, or a value
        that is not finite or is negative: every statistic here counts plays or sums rewards
        in [0, 1])."""
        known = set(self.stats())
        for key, value in stats.items():
            if key not in known:
                raise ValueError(f"unknown sampler statistic {key!r}")
            array = np.asarray(value, dtype=np.float64)
            if (
                array.shape != getattr(self, key).shape
                or not np.isfinite(array).all()
                or (array < 0).any()
            ):
                raise ValueError(f"sampler statistic {key!r} has the wrong shape or values")
            setattr(self, key, array)

    def __repr__(self) -> str:
        params = ", ".join(f"{k}={v}" for k, v in self.params().items())
        return f"{type(self).__name__}({self.num_arms} arms{', ' + params if params else ''})"


class DiscountedThompsonSampling(Sampler):
    """Algorithm 3. Args: discount γ ∈ (0, 1]; a0, b0 the Beta prior."""

    name = "dts"
    label = "DTS"

    def __init__(
        self, num_arms: int, seed: int = 0, discount: float = 0.8, a0: float = 1.0, b0: float = 1.0
    ) -> None:
        if not 0 < discount <= 1 or a0 <= 0 or b0 <= 0:
            raise ConfigError("DTS needs discount in (0, 1] and a0, b0 > 0")
        self.discount, self.a0, self.b0 = float(discount), float(a0), float(b0)
        super().__init__(num_arms, seed)

    def _reset_state(self) -> None:
        self.successes = np.zeros(self.num_arms)
        self.failures = np.zeros(self.num_arms)

    def posterior(self) -> tuple[np.ndarray, np.ndarray]:
        """The Beta parameters sampled from: ``(S + a0, F + b0)``."""
        return self.successes + self.a0, self.failures + self.b0

    def select(self) -> int:
        a, b = self.posterior()
        return self._argmax(self.rng.beta(a, b))

    def _update(self, arm: int, reward: float) -> None:
        self.successes *= self.discount
        self.failures *= self.discount
        self.successes[arm] += reward
        self.failures[arm] += 1.0 - reward

    def params(self):
        return {"discount": self.discount, "a0": self.a0, "b0": self.b0}

    def stats(self):
        return {"successes": self.successes.tolist(), "failures": self.failures.tolist()}


class ThompsonSampling(DiscountedThompsonSampling):
    """Stationary Thompson sampling (Beta-Bernoulli)."""

    name = "ts"
    label = "TS"

    def __init__(self, num_arms: int, seed: int = 0, a0: float = 1.0, b0: float = 1.0) -> None:
        super().__init__(num_arms, seed, discount=1.0, a0=a0, b0=b0)

    def params(self):
        return {"a0": self.a0, "b0": self.b0}


class _MeanSampler(Sampler):
    def _reset_state(self) -> None:
        self.counts = np.zeros(self.num_arms)
        self.sums = np.zeros(self.num_arms)

    def means(self) -> np.ndarray:
        return np.divide(self.sums, self.counts, out=np.zeros(self.num_arms), where=self.counts > 0)

    def _update(self, arm: int, reward: float) -> None:
        self.counts[arm] += 1
        self.sums[arm] += reward

    def _untried(self) -> int | None:
        untried = np.flatnonzero(self.counts == 0)
        return None if untried.size == 0 else int(self.rng.choice(untried))

    def stats(self):
        return {"counts": self.counts.tolist(), "sums": self.sums.tolist()}


class UCB1(_MeanSampler):
    name = "ucb"
    label = "UCB"

    def select(self) -> int:
        untried = self._untried()
        if untried is not None:
            return untried
        bonus = np.sqrt(2.0 * math.log(self.counts.sum()) / self.counts)
        return self._argmax(self.means() + bonus)


class EpsilonGreedy(_MeanSampler):
    name = "epsilon-greedy"
    label = "epsilon-greedy"

    def __init__(self, num_arms: int, seed: int = 0, epsilon: float = 0.1) -> None:
        if not 0 <= epsilon <= 1:
            raise ConfigError(f"epsilon must lie in [0, 1], got {epsilon}")
        self.epsilon = float(epsilon)
        super().__init__(num_arms, seed)

    def select(self) -> int:
        if self.rng.random() < self.epsilon:
            return int(self.rng.integers(self.num_arms))
        return self._argmax(self.means())

    def params(self):
        return {"epsilon": self.epsilon}


class DiscountedUCB(_MeanSampler):
    name = "discounted-ucb"
    label = "discounted-ucb"

    def __init__(
        self, num_arms: int, seed: int = 0, discount: float = 0.8, xi: float = 0.5
    ) -> None:
        if not 0 < discount <= 1 or xi <= 0:
            raise ConfigError("discounted UCB needs discount in (0, 1] and xi > 0")
        self.discount, self.xi = float(discount), float(xi)
        super().__init__(num_arms, seed)

    def select(self) -> int:
        untried = self._untried()
        if untried is not None:
            return untried
        total = self.counts.sum()
        bonus = 2.0 * np.sqrt(self.xi * max(math.log(total), 0.0) / self.counts)
        return self._argmax(self.means() + bonus)

    def _update(self, arm: int, reward: float) -> None:
        self.counts *= self.discount
        self.sums *= self.discount
        super()._update(arm, reward)

    def params(self):
        return {"discount": self.discount, "xi": self.xi}


class SlidingWindowUCB(_MeanSampler):
    name = "sliding-window-ucb"
    label = "sliding-window-ucb"

    def __init__(self, num_arms: int, seed: int = 0, window: int = 200, xi: float = 0.6) -> None:
        if window < 1 or xi <= 0:
            raise ConfigError("sliding-window UCB needs window ≥ 1 and xi > 0")
        self.window, self.xi = int(window), float(xi)
        super().__init__(num_arms, seed)

    def _reset_state(self) -> None:
        super()._reset_state()
        self.history: deque[tuple[int, float]] = deque()

    def select(self) -> int:
        untried = self._untried()
        if untried is not None:
            return untried
        bonus = np.sqrt(self.xi * math.log(min(self.t, self.window)) / self.counts)
        return self._argmax(self.means() + bonus)

    def _update(self, arm: int, reward: float) -> None:
        self.history.append((arm, reward))
        super()._update(arm, reward)
        if len(self.history) > self.window:
            old_arm, old_reward = self.history.popleft()
            self.counts[old_arm] -= 1
            self.sums[old_arm] -= old_reward

    def params(self):
        return {"window": self.window, "xi": self.xi}

    def stats(self):
        """The window itself (its plays in order), so that a saved sampler, e.g. the
        calibrated posterior, resumes with the same statistics."""
        arms = [float(a) for a, _ in self.history]
        return {"window_arms": arms, "window_rewards": [float(r) for _, r in self.history]}

    def load_stats(self, stats: dict[str, list[float]]) -> None:
        arms = np.asarray(stats.get("window_arms", []), dtype=np.float64)
        rewards = np.asarray(stats.get("window_rewards", []), dtype=np.float64)
        if (
            arms.shape != rewards.shape
            or arms.ndim != 1
            or arms.size > self.window
            or not np.isfinite(rewards).all()
            or ((rewards < 0) | (rewards > 1)).any()
            or not np.isin(arms, np.arange(self.num_arms)).all()
        ):
            raise ValueError("sliding-window UCB: bad saved window")
        self._reset_state()
        for arm, reward in zip(arms.astype(np.int64), rewards, strict=True):
            self.history.append((int(arm), float(reward)))
            super()._update(int(arm), float(reward))


class UniformRandom(Sampler):
    name = "random"
    label = "random"

    def _reset_state(self) -> None:
        pass

    def select(self) -> int:
        return int(self.rng.integers(self.num_arms))

    def _update(self, arm: int, reward: float) -> None:
        pass
