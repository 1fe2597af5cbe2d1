"""Calibration (paper §5.1): p_true(ε) from self-induced shifts, then a piecewise-stationary
Bernoulli bandit over the schedule ε = 0.5, 1.0, …, 2.5 (800 steps each) for every sampler.

``calibrate`` returns the shifts, the probabilities, the per-step regret of each sampler and
the final DTS posterior, which the ``calibrated`` meta-policy deploys.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium.utils import seeding

from skyshield.envs.simulator import DeconflictionSim
from skyshield.io import atomic_write_text
from skyshield.meta.registry import SAMPLERS, make_sampler
from skyshield.meta.samplers import Sampler
from skyshield.meta.shift import K_MULT, self_induced_shift

SCHEDULE = (0.5, 1.0, 1.5, 2.0, 2.5)
STEPS_PER_SEGMENT = 800


def collect_states(
    policy, scenario: str, num_states: int, seed: int = 0, episodes: int = 16
) -> np.ndarray:
    """``num_states`` observations visited by ``policy`` in ``episodes`` seeded episodes."""
    sim = DeconflictionSim.from_options(scenario, episodes)
    sim.reset(
        np.ones(episodes, dtype=bool), [seeding.np_random(seed + k)[0] for k in range(episodes)]
    )
    seen = []
    alive = np.ones(episodes, dtype=bool)
    while alive.any():
        obs = sim.observe()
        seen.append(obs[alive])
        _, terminated, truncated = sim.step(np.where(alive[:, None], policy.predict(obs), 0.0))
        alive &= ~(terminated | truncated)
    states = np.concatenate(seen)
    rng = np.random.default_rng(seed)
    return states[rng.choice(len(states), size=min(num_states, len(states)), replace=False)]


@dataclass
class CalibrationResult:
    """Everything calibration measured."""

    arm_names: list[str]
    schedule: list[float]
    shifts: np.ndarray  # (len(schedule), K) W1 shifts d
    p_true: np.ndarray  # (len(schedule), K)
    regret: dict[str, np.ndarray]  # sampler → cumulative regret per step
    arms_played: dict[str, np.ndarray]
    posteriors: dict[str, dict[str, Any]]  # sampler → its final state
    samples: dict[float, dict[str, np.ndarray]] = field(repr=False)  # ε → value samples

    def least_shifted(self) -> list[str]:
        return [self.arm_names[int(np.argmin(d))] for d in self.shifts]

    def to_dict(self) -> dict[str, Any]:
        return {
            "arms": self.arm_names,
            "schedule": self.schedule,
            "shifts": self.shifts.tolist(),
            "p_true": self.p_true.tolist(),
            "least_shifted": self.least_shifted(),
            "final_regret": {k: float(v[-1]) for k, v in self.regret.items()},
            "posteriors": self.posteriors,
        }


def run_bandit(
    sampler: Sampler, p_schedule: np.ndarray, steps_per_segment: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Play ``sampler`` on Bernoulli arms whose means change per segment; returns the
    cumulative regret and the arm of every step. Rewards come from ``seed``'s generator."""
    rng = np.random.default_rng(seed)
    total = len(p_schedule) * steps_per_segment
    regret, arms = np.empty(total), np.empty(total, dtype=np.int64)
    acc = 0.0
    for segment, p in enumerate(p_schedule):
        best = p.max()
        for i in range(steps_per_segment):
            t = segment * steps_per_segment + i
            arm = sampler.select()
            sampler.update(arm, float(rng.random() < p[arm]))
            acc += best - p[arm]
            regret[t], arms[t] = acc, arm
    return regret, arms


def calibrate(
    reference,
    members: Sequence,
    states: np.ndarray,
    schedule: Sequence[float] = SCHEDULE,
    steps_per_segment: int = STEPS_PER_SEGMENT,
    samplers: Sequence[str] = tuple(SAMPLERS),
    discount: float | None = None,
    k_mult: float = K_MULT,
    fw_steps: int = 10,
    seed: int = 0,
) -> CalibrationResult:
    """Shifts and p_true for each ε of ``schedule`` on ``states``, then every sampler on the
    piecewise-stationary bandit (the same reward stream seed for all samplers).

    ``discount`` applies to every sampler that has one (DTS, D-UCB); None keeps each
    sampler's own default."""
    arms = [reference.name, *(m.name for m in members)]
    settings = {} if discount is None else {"discount": discount}
    shifts, probs, samples = [], [], {}
    for i, eps in enumerate(schedule):
        d, p, s = self_induced_shift(
            reference, members, states, eps, steps=fw_steps, seed=seed + i, k_mult=k_mult
        )
        shifts.append(d)
        probs.append(p)
        samples[float(eps)] = s
    p_schedule = np.array(probs)
    regret, played, posteriors = {}, {}, {}
    for name in samplers:
        sampler = make_sampler(name, len(arms), seed=seed, settings=settings)
        regret[name], played[name] = run_bandit(sampler, p_schedule, steps_per_segment, seed + 1000)
        posteriors[name] = sampler.state()
    return CalibrationResult(
        arms,
        [float(e) for e in schedule],
        np.array(shifts),
        p_schedule,
        regret,
        played,
        posteriors,
        samples,
    )


def write_calibration(result: CalibrationResult, directory: str | Path) -> list[Path]:
    """calibration.json, regret.csv (every 10th step) and Figs 7, 8 and the regret curves."""
    import csv
    import io

    from skyshield.meta.figures import regret_figure, shift_figure, value_distributions_figure

    directory = Path(directory)
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["step", *result.regret])
    n = len(next(iter(result.regret.values())))
    for t in range(0, n, 10):
        writer.writerow([t + 1, *(f"{curve[t]:.3f}" for curve in result.regret.values())])
    top = max(result.schedule)
    return [
        atomic_write_text(directory / "calibration.json", json.dumps(result.to_dict(), indent=2)),
        atomic_write_text(directory / "regret.csv", buffer.getvalue()),
        value_distributions_figure(
            result.samples[top], top, directory / "fig7_value_distributions.png"
        ),
        shift_figure(
            result.schedule,
            result.arm_names,
            result.shifts,
            result.p_true,
            directory / "fig8_shift_vs_eps.png",
        ),
        regret_figure(result.regret, n // len(result.schedule), directory / "regret.png"),
    ]
