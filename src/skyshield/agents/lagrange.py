"""Lagrange multipliers of constrained training, one per member of a population.

A constrained member maximises its return subject to an expected episode cost below a limit
``d`` (a constrained MDP, Altman 1999): ``max_π J_r(π)  s.t.  J_c(π) ≤ d``, whose Lagrangian
``J_r − λ (J_c − d)`` the actor ascends for the current ``λ ≥ 0`` while ``λ`` follows the
observed episode costs ``J_c``. Two rules:

* ``lagrangian`` (dual ascent, as OmniSafe's DDPG-Lag): ``λ ← (λ + η (J_c − d))₊``;
* ``pid-lagrangian`` (Stooke, Achiam and Abbeel 2020, Algorithm 2): with ``Δ = J_c − d``,
  ``I ← (I + Δ)₊``, ``∂ = (J_c − J_c,prev)₊`` and ``λ = (K_P Δ + K_I I + K_D ∂)₊``, which
  damps the overshoot and the cost oscillations dual ascent shows.

``λ`` rises while the episode cost exceeds the limit and falls (down to 0) while it stays
below. Each member's multiplier sees only that member's episodes.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from skyshield.config import CONSTRAINTS, TrainConfig
from skyshield.errors import CheckpointError


class LagrangeMultiplier:
    """``(P,)`` multipliers ``λ ≥ 0`` updated from each member's episode costs.

    Args:
        members: population size ``P``.
        rule: ``lagrangian`` or ``pid-lagrangian``.
        cost_limit: ``d``, the episode cost each member should stay below (≥ 0).
        lr: ``η`` of dual ascent.
        gains: ``(K_P, K_I, K_D)`` of the PID rule.
        initial: ``λ`` before the first episode (dual ascent; the PID rule starts from
            ``(K_I · I₀)₊`` with ``I₀ = initial / K_I`` so that both start at ``initial``).
    """

    def __init__(
        self,
        members: int,
        rule: str,
        cost_limit: float,
        lr: float,
        gains: tuple[float, float, float],
        initial: float = 0.0,
    ) -> None:
        if rule not in CONSTRAINTS[1:]:
            raise ValueError(f"rule must be one of {', '.join(CONSTRAINTS[1:])}, got {rule!r}")
        self.rule, self.cost_limit, self.lr = rule, float(cost_limit), float(lr)
        self.kp, self.ki, self.kd = (float(g) for g in gains)
        self.value = np.full(members, float(initial))
        start = initial / self.ki if (rule == "pid-lagrangian" and self.ki > 0) else 0.0
        self.integral = np.full(members, float(start))
        self.previous = np.zeros(members)
        self.episodes = np.zeros(members, dtype=np.int64)

    @classmethod
    def from_config(cls, members: int, config: TrainConfig) -> LagrangeMultiplier:
        """The multipliers of a constrained ``config`` (``constraint`` ≠ ``none``)."""
        kp, ki, kd = config.pid_gains
        return cls(
            members,
            config.constraint,
            config.cost_limit,
            config.lagrange_lr,
            (kp, ki, kd),
            config.lagrange_init,
        )

    def observe(self, member: int, episode_cost: float) -> float:
        """Update member ``member``'s ``λ`` with one episode's cost; returns the new ``λ``."""
        if not np.isfinite(episode_cost) or episode_cost < 0:
            raise ValueError(f"an episode cost must be finite and ≥ 0, got {episode_cost!r}")
        m, delta = member, float(episode_cost) - self.cost_limit
        if self.rule == "lagrangian":
            self.value[m] = max(0.0, self.value[m] + self.lr * delta)
        else:
            self.integral[m] = max(0.0, self.integral[m] + delta)
            rise = max(0.0, float(episode_cost) - self.previous[m]) if self.episodes[m] else 0.0
            self.value[m] = max(0.0, self.kp * delta + self.ki * self.integral[m] + self.kd * rise)
        self.previous[m] = float(episode_cost)
        self.episodes[m] += 1
        return float(self.value[m])

    def state(self, member: int) -> dict[str, Any]:
        """Member ``member``'s state, JSON-ready (for checkpoints)."""
        m = member
        return {
            "rule": self.rule,
            "value": float(self.value[m]),
            "integral": float(self.integral[m]),
            "previous": float(self.previous[m]),
            "episodes": int(self.episodes[m]),
        }

    def load(self, member: int, state: Mapping[str, Any], where: str) -> None:
        """Restore member ``member`` from :meth:`state` (CheckpointError if it does not fit)."""
        try:
            if state["rule"] != self.rule:
                raise CheckpointError(
                    f"{where} was trained with the {state['rule']} rule, not {self.rule}"
                )
            values = [float(state[k]) for k in ("value", "integral", "previous")]
            episodes = int(state["episodes"])
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(f"{where} has no usable multiplier state ({exc})") from None
        if not all(np.isfinite(v) and v >= 0 for v in values) or episodes < 0:
            raise CheckpointError(f"{where} has an invalid multiplier state {dict(state)}")
        self.value[member], self.integral[member], self.previous[member] = values
        self.episodes[member] = episodes
