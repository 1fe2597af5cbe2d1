"""Samplers for piecewise-stationary rewards: UCB indices with a change-point detector.

Each arm keeps the rewards it received since its last *restart*; a detector watches them and,
on an alarm, forgets the arm's past (``local`` restart) or every arm's (``global``). Between
alarms the index is an ordinary UCB-type index on the kept rewards, and a small amount of
forced exploration keeps every arm sampled often enough for a change on an arm that is not
being played to be seen at all.

* ``glr-klucb`` — GLR-klUCB (Besson, Kaufmann, Maillard and Seznec, "Efficient change-point
  detection for tackling piecewise-stationary bandits", JMLR 2022): kl-UCB index
  ``max{q : n kl(x̄, q) ≤ ln(t − τ_a)}``; after each reward, the Bernoulli generalised
  likelihood ratio test on the played arm's kept rewards,
  ``max_s [s kl(x̄_{1:s}, x̄_{1:n}) + (n − s) kl(x̄_{s+1:n}, x̄_{1:n})] ≥ β(n, δ)``,
  ``β(n, δ) = ln(3 n^{3/2} / δ)`` (their practical threshold), ``δ = 1/√T``; forced
  exploration with rate ``α = √(ln T / T)`` (deterministic, as in M-UCB: the first ``K`` of
  every ``⌊K/α⌋`` steps go round the arms). Local restarts by default.
* ``m-ucb`` — M-UCB (Cao, Wen, Kveton and Xie, AISTATS 2019): UCB1 on the rewards since the
  last (global) restart; an alarm when an arm's last ``w`` rewards split in halves differ in
  sum by more than ``b = √((w/2) ln(2 K T²))``; forced exploration rate γ.
* ``cusum-ucb`` — CUSUM-UCB (Liu, Lee and Shroff, AAAI 2018): per arm, the mean of its first
  ``M`` rewards after a restart is the reference ``u``; two-sided CUSUM
  ``g⁺ ← max(0, g⁺ + x − u − ε)``, ``g⁻ ← max(0, g⁻ + u − x − ε)``, alarm when either
  exceeds ``h = ln(T/Υ)``; with probability ``α = √((Υ/T) ln(T/Υ))`` a uniformly random arm;
  otherwise UCB ``x̄_a + √(2 ln n / n_a)`` with ``n`` the kept rewards of all arms. Local
  restarts.

``T`` (``horizon``) is the number of decisions the sampler expects; ``Υ`` (``changes``) the
number of changes. Rewards may be fractional in [0, 1] (the Bernoulli kl bounds any
[0, 1]-valued reward's). Every alarm is logged in ``alarms`` (the step ``t`` at which it rang
and the arm whose rewards rang it), so detection delays and false alarms can be measured.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from skyshield.errors import ConfigError
from skyshield.meta.samplers import Sampler

_KL_EPS = 1e-9


def bernoulli_kl(p: np.ndarray | float, q: np.ndarray | float) -> np.ndarray:
    """``kl(p, q)`` between Bernoulli laws, elementwise, with both clipped to (0, 1)."""
    p = np.clip(p, _KL_EPS, 1.0 - _KL_EPS)
    q = np.clip(q, _KL_EPS, 1.0 - _KL_EPS)
    return p * np.log(p / q) + (1.0 - p) * np.log((1.0 - p) / (1.0 - q))


def kl_ucb(means: np.ndarray, counts: np.ndarray, levels: np.ndarray, iters: int = 40):
    """``max{q ∈ [x̄, 1] : n kl(x̄, q) ≤ level}`` per arm, by bisection (all arms at once)."""
    low, high = means.copy(), np.ones_like(means)
    bound = levels / np.maximum(counts, 1.0)
    for _ in range(iters):
        mid = 0.5 * (low + high)
        ok = bernoulli_kl(means, mid) <= bound
        low = np.where(ok, mid, low)
        high = np.where(ok, high, mid)
    return low


def bernoulli_glr(rewards: np.ndarray) -> float:
    """The Bernoulli GLR statistic of one change in ``rewards`` (0 for fewer than 2)."""
    n = rewards.size
    if n < 2:
        return 0.0
    cumulative = np.cumsum(rewards)
    s = np.arange(1, n)
    mean_all = cumulative[-1] / n
    before = cumulative[:-1] / s
    after = (cumulative[-1] - cumulative[:-1]) / (n - s)
    stat = s * bernoulli_kl(before, mean_all) + (n - s) * bernoulli_kl(after, mean_all)
    return float(stat.max())


class ChangeDetectingSampler(Sampler):
    """Base class: kept rewards per arm since its last restart, an alarm log, restarts.

    Subclasses implement :meth:`_alarm` (does the played arm's detector ring?) and
    :meth:`select`; ``restart`` is ``local`` (forget the arm) or ``global`` (forget all).
    """

    restart = "local"

    def __init__(self, num_arms: int, seed: int = 0, horizon: int = 1000) -> None:
        self.horizon = self.check_horizon(horizon)
        super().__init__(num_arms, seed)

    @classmethod
    def check_horizon(cls, horizon: int) -> int:
        if not isinstance(horizon, int) or isinstance(horizon, bool) or horizon < 2:
            raise ConfigError(f"{cls.name}: horizon must be an integer ≥ 2, got {horizon!r}")
        return horizon

    def _reset_state(self) -> None:
        self.kept: list[list[float]] = [[] for _ in range(self.num_arms)]
        self.restarted_at = np.zeros(self.num_arms)  # t of each arm's last restart
        self.alarms: list[tuple[int, int]] = []

    @property
    def counts(self) -> np.ndarray:
        return np.array([len(k) for k in self.kept], dtype=np.float64)

    def means(self) -> np.ndarray:
        counts = self.counts
        sums = np.array([sum(k) for k in self.kept])
        return np.divide(sums, counts, out=np.zeros(self.num_arms), where=counts > 0)

    def _untried(self) -> int | None:
        untried = np.flatnonzero(self.counts == 0)
        return None if untried.size == 0 else int(self.rng.choice(untried))

    def _update(self, arm: int, reward: float) -> None:
        self.kept[arm].append(reward)
        self._observe(arm, reward)
        if self._alarm(arm):
            self.alarms.append((self.t, arm))
            for a in range(self.num_arms) if self.restart == "global" else (arm,):
                self.kept[a] = []
                self.restarted_at[a] = self.t
                self._forget(a)

    def _observe(self, arm: int, reward: float) -> None:
        """Update any running detector statistic (default: none)."""

    def _forget(self, arm: int) -> None:
        """Clear the running detector statistics of ``arm`` (default: none)."""

    def _alarm(self, arm: int) -> bool:
        raise NotImplementedError

    def _forced_arm(self, rate: float) -> int | None:
        """Deterministic forced exploration: the first ``K`` steps of every ``⌊K/rate⌋``."""
        if rate <= 0:
            return None
        period = max(self.num_arms, int(self.num_arms / rate))
        slot = self.t % period
        return slot if slot < self.num_arms else None

    # -------------------------------------------------------------- saved state
    def stats(self) -> dict[str, list[float]]:
        """The kept rewards (flattened, with their arms), restart times and alarm log."""
        arms = [float(a) for a, kept in enumerate(self.kept) for _ in kept]
        return {
            "kept_arms": arms,
            "kept_rewards": [float(r) for kept in self.kept for r in kept],
            "restarted_at": self.restarted_at.tolist(),
            "alarm_steps": [float(t) for t, _ in self.alarms],
            "alarm_arms": [float(a) for _, a in self.alarms],
        }

    def load_stats(self, stats: dict[str, list[float]]) -> None:
        arms = np.asarray(stats.get("kept_arms", []), dtype=np.float64)
        rewards = np.asarray(stats.get("kept_rewards", []), dtype=np.float64)
        restarted = np.asarray(stats.get("restarted_at", np.zeros(self.num_arms)), dtype=float)
        alarm_steps = np.asarray(stats.get("alarm_steps", []), dtype=np.float64)
        alarm_arms = np.asarray(stats.get("alarm_arms", []), dtype=np.float64)
        if (
            arms.shape != rewards.shape
            or arms.ndim != 1
            or restarted.shape != (self.num_arms,)
            or alarm_steps.shape != alarm_arms.shape
            or not np.isfinite(rewards).all()
            or ((rewards < 0) | (rewards > 1)).any()
            or not np.isin(arms, np.arange(self.num_arms)).all()
            or not np.isin(alarm_arms, np.arange(self.num_arms)).all()
        ):
            raise ValueError(f"{self.name}: bad saved statistics")
        self._reset_state()
        self.restarted_at = restarted
        self.alarms = [(int(t), int(a)) for t, a in zip(alarm_steps, alarm_arms, strict=True)]
        for arm, reward in zip(arms.astype(np.int64), rewards, strict=True):
            self.kept[int(arm)].append(float(reward))
            self._observe(int(arm), float(reward))


class GLRklUCB(ChangeDetectingSampler):
    """GLR-klUCB. Args: horizon T; delta (default 1/√T); alpha, the forced-exploration
    rate (default √(ln T / T)); restart ``local`` or ``global``."""

    name = "glr-klucb"
    label = "GLR-klUCB"

    def __init__(
        self,
        num_arms: int,
        seed: int = 0,
        horizon: int = 1000,
        delta: float | None = None,
        alpha: float | None = None,
        restart: str = "local",
    ) -> None:
        if restart not in ("local", "global"):
            raise ConfigError(f"GLR-klUCB restart must be 'local' or 'global', got {restart!r}")
        self.check_horizon(horizon)
        self.delta = 1.0 / math.sqrt(horizon) if delta is None else float(delta)
        self.alpha = math.sqrt(math.log(horizon) / horizon) if alpha is None else float(alpha)
        if not 0 < self.delta < 1 or not 0 <= self.alpha <= 1:
            raise ConfigError("GLR-klUCB needs delta in (0, 1) and alpha in [0, 1]")
        self.restart = restart
        super().__init__(num_arms, seed, horizon)

    def threshold(self, n: int) -> float:
        """β(n, δ) = ln(3 n^{3/2} / δ)."""
        return math.log(3.0 * n**1.5 / self.delta)

    def select(self) -> int:
        forced = self._forced_arm(self.alpha)
        if forced is not None:
            return forced
        untried = self._untried()
        if untried is not None:
            return untried
        elapsed = np.maximum(self.t - self.restarted_at, 2.0)
        return self._argmax(kl_ucb(self.means(), self.counts, np.log(elapsed)))

    def _alarm(self, arm: int) -> bool:
        kept = self.kept[arm]
        return len(kept) >= 2 and bernoulli_glr(np.asarray(kept)) >= self.threshold(len(kept))

    def params(self):
        return {
            "horizon": self.horizon,
            "delta": self.delta,
            "alpha": self.alpha,
            "restart": self.restart,
        }


class MUCB(ChangeDetectingSampler):
    """M-UCB. Args: horizon T; window w (even); threshold b (default √((w/2) ln(2KT²)));
    gamma, the forced-exploration rate."""

    name = "m-ucb"
    label = "M-UCB"
    restart = "global"

    def __init__(
        self,
        num_arms: int,
        seed: int = 0,
        horizon: int = 1000,
        window: int = 50,
        threshold: float | None = None,
        gamma: float = 0.05,
    ) -> None:
        self.check_horizon(horizon)
        if window < 2 or window % 2 or not 0 <= gamma <= 1:
            raise ConfigError("M-UCB needs an even window ≥ 2 and gamma in [0, 1]")
        self.window, self.gamma = int(window), float(gamma)
        self.threshold = (
            math.sqrt(window / 2 * math.log(2 * num_arms * horizon**2))
            if threshold is None
            else float(threshold)
        )
        if self.threshold <= 0:
            raise ConfigError(f"M-UCB threshold must be > 0, got {self.threshold}")
        super().__init__(num_arms, seed, horizon)

    def select(self) -> int:
        forced = self._forced_arm(self.gamma)
        if forced is not None:
            return forced
        untried = self._untried()
        if untried is not None:
            return untried
        counts = self.counts
        elapsed = max(self.t - float(self.restarted_at.min()), 2.0)
        return self._argmax(self.means() + np.sqrt(2.0 * math.log(elapsed) / counts))

    def _alarm(self, arm: int) -> bool:
        kept = self.kept[arm]
        if len(kept) < self.window:
            return False
        half = self.window // 2
        last = kept[-self.window :]
        return abs(sum(last[half:]) - sum(last[:half])) > self.threshold

    def params(self):
        return {
            "horizon": self.horizon,
            "window": self.window,
            "threshold": self.threshold,
            "gamma": self.gamma,
        }


class CUSUMUCB(ChangeDetectingSampler):
    """CUSUM-UCB. Args: horizon T; changes Υ; warmup M; drift ε; threshold h (default
    ln(T/Υ)); alpha, the probability of a random arm (default √((Υ/T) ln(T/Υ)))."""

    name = "cusum-ucb"
    label = "CUSUM-UCB"

    def __init__(
        self,
        num_arms: int,
        seed: int = 0,
        horizon: int = 1000,
        changes: int = 5,
        warmup: int = 100,
        drift: float = 0.05,
        threshold: float | None = None,
        alpha: float | None = None,
    ) -> None:
        self.check_horizon(horizon)
        if not 1 <= changes < horizon or warmup < 1 or drift < 0:
            raise ConfigError("CUSUM-UCB needs 1 ≤ changes < horizon, warmup ≥ 1, drift ≥ 0")
        ratio = horizon / changes
        self.changes, self.warmup, self.drift = int(changes), int(warmup), float(drift)
        self.threshold = math.log(ratio) if threshold is None else float(threshold)
        self.alpha = min(1.0, math.sqrt(math.log(ratio) / ratio)) if alpha is None else float(alpha)
        if self.threshold <= 0 or not 0 <= self.alpha <= 1:
            raise ConfigError("CUSUM-UCB needs threshold > 0 and alpha in [0, 1]")
        super().__init__(num_arms, seed, horizon)

    def _reset_state(self) -> None:
        super()._reset_state()
        self.g_up = np.zeros(self.num_arms)
        self.g_down = np.zeros(self.num_arms)

    def _observe(self, arm: int, reward: float) -> None:
        kept = self.kept[arm]
        if len(kept) <= self.warmup:
            return
        reference = sum(kept[: self.warmup]) / self.warmup
        self.g_up[arm] = max(0.0, self.g_up[arm] + reward - reference - self.drift)
        self.g_down[arm] = max(0.0, self.g_down[arm] + reference - reward - self.drift)

    def _forget(self, arm: int) -> None:
        self.g_up[arm] = self.g_down[arm] = 0.0

    def _alarm(self, arm: int) -> bool:
        return bool(max(self.g_up[arm], self.g_down[arm]) > self.threshold)

    def select(self) -> int:
        if self.rng.random() < self.alpha:
            return int(self.rng.integers(self.num_arms))
        untried = self._untried()
        if untried is not None:
            return untried
        counts = self.counts
        return self._argmax(self.means() + np.sqrt(2.0 * math.log(counts.sum()) / counts))

    def params(self) -> dict[str, Any]:
        return {
            "horizon": self.horizon,
            "changes": self.changes,
            "warmup": self.warmup,
            "drift": self.drift,
            "threshold": self.threshold,
            "alpha": self.alpha,
        }
