"""Calibration figures: value distributions (paper Fig 7), shift against ε (Fig 8), regret."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from skyshield.envs.render import new_figure, save_figure


def value_distributions_figure(
    samples: Mapping[str, np.ndarray], eps: float, path: str | Path
) -> Path:
    """Paper Fig 7: the clean DDPG value distribution and each arm's under attack."""
    fig = new_figure((7.5, 4.5))
    ax = fig.add_subplot()
    everything = np.concatenate(list(samples.values()))
    bins = np.linspace(everything.min(), everything.max(), 50)
    for name, z in samples.items():
        clean = name == "clean"
        ax.hist(
            z,
            bins=bins,
            histtype="stepfilled" if clean else "step",
            alpha=0.35 if clean else 0.9,
            lw=1.4,
            color="0.4" if clean else None,
            label="DDPG, clean states" if clean else f"{name}, attacked",
        )
    ax.set_xlabel("state-action value Q")
    ax.set_ylabel("states")
    ax.set_title(f"Value distributions, clean vs self-induced Frank–Wolfe attack (ε = {eps:g})")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return save_figure(fig, path)


def shift_figure(
    schedule: Sequence[float],
    names: Sequence[str],
    shifts: np.ndarray,
    p_true: np.ndarray,
    path: str | Path,
) -> Path:
    """Paper Fig 8: W1 shift vs ε and p_true vs ε, one line per arm."""
    fig = new_figure((10.0, 4.0))
    left, right = fig.subplots(1, 2)
    for k, name in enumerate(names):
        left.plot(schedule, shifts[:, k], marker="o", label=name)
        right.plot(schedule, p_true[:, k], marker="o", label=name)
    left.set_xlabel("attack budget ε (normalised units)")
    left.set_ylabel("W1 value shift d")
    left.set_title("Value-distribution shift")
    right.set_xlabel("attack budget ε (normalised units)")
    right.set_ylabel("p_true (eq 20)")
    right.set_title("Bernoulli success probability")
    for ax in (left, right):
        ax.grid(alpha=0.3)
    right.legend(fontsize=7)
    return save_figure(fig, path)


def regret_figure(regret: Mapping[str, np.ndarray], segment: int, path: str | Path) -> Path:
    """Cumulative regret of each sampler on the piecewise-stationary calibration bandit."""
    fig = new_figure((7.0, 4.5))
    ax = fig.add_subplot()
    for name, curve in regret.items():
        ax.plot(np.arange(1, len(curve) + 1), curve, label=name, lw=1.5)
    n = max(len(c) for c in regret.values())
    for x in range(segment, n, segment):
        ax.axvline(x, color="0.8", lw=0.8, zorder=0)
    ax.set_xlabel("step (ε changes at the grey lines)")
    ax.set_ylabel("cumulative regret")
    ax.set_title("Sampler regret on the calibration schedule")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path)
