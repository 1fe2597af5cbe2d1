"""Training and result figures: learning curves with uncertainty bands (paper Fig 5), ΔH vs
α (Fig 6), metrics against ε (Figs 10–12) and grouped bars (Figs 9, 13). The calibration
figures (Figs 7, 8, regret) are in :mod:`skyshield.meta.figures`."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, cast

import numpy as np

from skyshield.envs.render import new_figure, save_figure


def _figure(figsize=(7.0, 4.5)):
    return new_figure(figsize)


def _many_colours(ax, n: int) -> None:
    """Distinct colours for up to 20 lines (the default cycle repeats after 10)."""
    if n > 10:
        from matplotlib import colormaps
        from matplotlib.colors import ListedColormap

        ax.set_prop_cycle(color=cast(ListedColormap, colormaps["tab20"]).colors)


def rolling(values: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Trailing rolling mean and standard deviation (shorter windows at the start)."""
    values = np.asarray(values, dtype=np.float64)
    mean, std = np.empty_like(values), np.empty_like(values)
    for i in range(values.size):
        chunk = values[max(0, i - window + 1) : i + 1]
        mean[i], std[i] = chunk.mean(), chunk.std()
    return mean, std


def learning_curves(
    curves: Mapping[str, Sequence[Sequence[float] | np.ndarray]],
    path: str | Path,
    exploration_episodes: int = 0,
    window: int = 10,
    title: str = "Training episode reward",
) -> Path:
    """One line per agent: mean over seeds of the rolling-mean episode reward, with a band.

    Args:
        curves: agent label → one reward sequence per training seed.
        path: PNG to write.
        exploration_episodes: drawn as a shaded "random actions" region.
        window: rolling window (episodes).

    The band is ±1 standard deviation across seeds when there are several, otherwise the
    rolling standard deviation of the single run (the spread of its recent episodes).
    """
    fig = _figure()
    ax = fig.add_subplot()
    for label, runs in curves.items():
        n = min(len(r) for r in runs)
        if n == 0:
            continue
        stacked = np.array([rolling(np.asarray(r[:n]), window)[0] for r in runs])
        mean = stacked.mean(axis=0)
        if len(runs) > 1:
            band = stacked.std(axis=0)
        else:
            band = rolling(np.asarray(runs[0][:n]), window)[1]
        x = np.arange(n)
        (line,) = ax.plot(x, mean, label=f"{label} (n={len(runs)})", lw=1.6)
        ax.fill_between(x, mean - band, mean + band, color=line.get_color(), alpha=0.18, lw=0)
    if exploration_episodes:
        ax.axvspan(
            -0.5,
            exploration_episodes - 0.5,
            color="0.85",
            zorder=0,
            label="exploration (random actions)",
        )
    ax.set_xlabel("training episode")
    ax.set_ylabel(f"episode reward (rolling mean, {window} episodes)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    return save_figure(fig, path)


def delta_h_figure(rows: Sequence[Mapping[str, Any]], threshold: float, path: str | Path) -> Path:
    """ΔH against α (paper Fig 6): kept members filled, dropped ones hollow, H_th dashed."""
    fig = _figure((6.0, 4.0))
    ax = fig.add_subplot()
    points = [
        (r["alpha"], r["delta_h"], r["kept"])
        for r in rows
        if r.get("delta_h") is not None and math.isfinite(r["delta_h"])
    ]
    reference = [(a, g) for a, g, _ in points if a == 0.0]
    points = [p for p in points if p[0] > 0.0]
    if reference:
        ax.scatter(
            *zip(*reference, strict=True),
            s=60,
            marker="D",
            color="black",
            label="DDPG (reference)",
            zorder=3,
        )
    if points:
        alpha, gap, kept = (np.array(v) for v in zip(*points, strict=True))
        ax.plot(alpha, gap, color="0.5", lw=1, zorder=1)
        ax.scatter(alpha[kept], gap[kept], s=50, color="tab:blue", label="kept", zorder=2)
        ax.scatter(
            alpha[~kept],
            gap[~kept],
            s=50,
            facecolors="none",
            edgecolors="tab:red",
            label="dropped",
            zorder=2,
        )
    ax.axhline(threshold, ls="--", color="tab:red", lw=1, label=f"H_th = {threshold:g}")
    ax.set_xlabel("adversary weight α (0 = DDPG)")
    ax.set_ylabel("ΔH = H_rand − max H_opt (nats)")
    ax.set_title("Reward-entropy gap between exploration and exploitation")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def summary_cell(
    summary, method: str, attack: str, eps: float = 0.0, threat_model: str | None = None
):
    """The summary row of (method, attack, eps[, threat model]), or None."""
    for row in summary:
        if (
            row["method"] == method
            and row["attack"] == attack
            and abs(float(row["eps"]) - eps) < 1e-9
            and (threat_model is None or row.get("threat_model") == threat_model)
        ):
            return row
    return None


def metric_vs_eps_figure(
    summary: Sequence[Mapping[str, Any]],
    metric: str,
    label: str,
    methods: Sequence[str],
    path: str | Path,
    attack: str = "pgd",
    title: str | None = None,
    scale: float = 1.0,
    threat_model: str | None = None,
) -> Path:
    """A metric's mean and 95% CI against the attack budget, one line per method; ε = 0 is
    the clean (no-attack) cell. Paper Figs 10–12 (one threat model)."""
    fig = _figure((8.0, 4.8))
    ax = fig.add_subplot()
    _many_colours(ax, len(methods))
    eps_values = sorted({float(r["eps"]) for r in summary if r["attack"] == attack})
    for i, method in enumerate(methods):
        xs, ys, lo, hi = [], [], [], []
        for eps in [0.0, *eps_values]:
            row = (
                summary_cell(summary, method, "none", 0.0)
                if eps == 0.0
                else summary_cell(summary, method, attack, eps, threat_model)
            )
            if row is None:
                continue
            xs.append(eps + (i - len(methods) / 2) * 0.012)
            ys.append(row[f"{metric}_mean"] * scale)
            lo.append((row[f"{metric}_mean"] - row[f"{metric}_low"]) * scale)
            hi.append((row[f"{metric}_high"] - row[f"{metric}_mean"]) * scale)
        if xs:
            ax.errorbar(xs, ys, yerr=[lo, hi], marker="o", ms=4, capsize=3, lw=1.3, label=method)
    ax.set_xlabel(f"{attack.upper()} budget ε (0 = no attack)")
    ax.set_ylabel(label)
    ax.set_title(
        title
        or f"{label} under {attack.upper()}"
        f"{f' ({threat_model})' if threat_model else ''} (mean, 95% CI)"
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    return save_figure(fig, path)


def grouped_bar_figure(
    summary: Sequence[Mapping[str, Any]],
    metric: str,
    label: str,
    methods: Sequence[str],
    cells: Sequence[tuple],
    cell_labels: Sequence[str],
    path: str | Path,
    title: str,
    scale: float = 1.0,
) -> Path:
    """Bars of a metric (mean ± 95% CI) per method, grouped by attack cell (Figs 9, 13);
    a cell is ``(attack, eps)`` or ``(attack, eps, threat model)``."""
    fig = _figure((8.5, 4.8))
    ax = fig.add_subplot()
    _many_colours(ax, len(methods))
    width = 0.8 / max(len(methods), 1)
    for i, method in enumerate(methods):
        xs, ys, lo, hi = [], [], [], []
        for j, cell in enumerate(cells):
            row = summary_cell(summary, method, *cell)
            if row is None:
                continue
            xs.append(j + (i - (len(methods) - 1) / 2) * width)
            ys.append(row[f"{metric}_mean"] * scale)
            lo.append((row[f"{metric}_mean"] - row[f"{metric}_low"]) * scale)
            hi.append((row[f"{metric}_high"] - row[f"{metric}_mean"]) * scale)
        ax.bar(xs, ys, width=width * 0.95, yerr=[lo, hi], capsize=2, label=method)
    ax.set_xticks(range(len(cells)), cell_labels)
    ax.set_ylabel(label)
    ax.set_title(title)
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=7, ncol=2)
    return save_figure(fig, path)


def campaign_figures(summary: Mapping[str, Any], out: str | Path) -> list[Path]:
    """A campaign's figures (claim C7): the dynamic regret of the adaptive and calibrated
    meta-policies against the per-segment best member, with the √(K M T ln T) shape of
    Theorems 1–2 scaled to the adaptive curve's end (growth rates, not constants), one
    line per training seed; and, for missions, the reward gap to the segment's best member
    in the flights after each change (mean over changes and seeds)."""
    out = Path(out)
    per_seed = summary["per_seed"]
    fig = _figure()
    ax = fig.add_subplot()
    colours = {"adaptive": "tab:blue", "calibrated": "tab:orange"}
    for i, run in enumerate(per_seed):
        for method, curve in run["regret"].items():
            flights = np.arange(1, len(curve) + 1)
            ax.plot(
                flights,
                curve,
                color=colours[method],
                alpha=0.8,
                lw=1.4,
                label=f"{method} meta-policy" if i == 0 else None,
            )
    adaptive_end = np.mean([run["regret"]["adaptive"][-1] for run in per_seed])
    bound = np.asarray(per_seed[0]["regret_bound_shape"])
    if bound.size and bound[-1] > 0 and adaptive_end > 0:
        ax.plot(
            np.arange(1, bound.size + 1),
            bound * adaptive_end / bound[-1],
            "k--",
            lw=1,
            label="√(K·M·T·ln T), scaled",
        )
    ax.axhline(0.0, color="grey", lw=0.8)
    ax.set_xlabel("flight of the campaign")
    ax.set_ylabel("cumulative reward below the per-segment best member")
    ax.set_title(f"Campaign {summary['campaign']}: dynamic regret (one line per training seed)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    paths = [save_figure(fig, out / "regret.png")]
    if summary["kind"] == "mission":
        fig = _figure()
        ax = fig.add_subplot()
        for method, colour in colours.items():
            curves = [run["recovery"][method] for run in per_seed if method in run["recovery"]]
            if curves:
                table = np.asarray(curves, dtype=float)
                counts = np.isfinite(table).sum(axis=0)
                mean = np.divide(
                    np.nansum(table, axis=0),
                    counts,
                    out=np.full(counts.size, np.nan),
                    where=counts > 0,
                )
                ax.plot(
                    np.arange(1, mean.size + 1),
                    mean,
                    marker="o",
                    color=colour,
                    label=f"{method} meta-policy",
                )
        ax.axhline(0.0, color="grey", lw=0.8, label="the segment's best member")
        ax.set_xlabel("flights since the attack changed")
        ax.set_ylabel("reward minus the segment's best member's")
        ax.set_title(f"Campaign {summary['campaign']}: return after each change")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        paths.append(save_figure(fig, out / "recovery.png"))
    return paths
