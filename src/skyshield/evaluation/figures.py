"""Training and result figures: learning curves with uncertainty bands (paper Fig 5), ΔH vs
α (Fig 6), metrics against ε (Figs 10–12), grouped bars (Figs 9, 13) and the run-time
assurance shield's trajectory figure (where the monitor intervened). The calibration
figures (Figs 7, 8, regret) are in :mod:`skyshield.meta.figures`."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np

from skyshield.envs.render import Trajectory, frame_3d, new_figure, save_figure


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
    _legend(fig, ax, len(methods))
    return save_figure(fig, path)


#: More series than this get their legend beside the axes, not over the data.
LEGEND_INSIDE_MAX = 6


def _legend(fig, ax, series: int) -> None:
    """The legend over the data for a few series; beside the axes (the figure widened to
    keep the axes' size) for more than :data:`LEGEND_INSIDE_MAX`."""
    if series <= LEGEND_INSIDE_MAX:
        ax.legend(fontsize=7, ncol=2)
        return
    width, height = fig.get_size_inches()
    fig.set_size_inches(width + 3.0, height)
    fig.legend(*ax.get_legend_handles_labels(), loc="outside right upper", fontsize=7)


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
    _legend(fig, ax, len(methods))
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


# ------------------------------------------------------------ the shield's flights
@dataclass
class ShieldFlight:
    """One episode as flown in :func:`fly_shield_comparison`.

    Attributes:
        label: who flew it (``IFDS planner``, ``DDPG``, ``DDPG + shield``).
        result: its :class:`~skyshield.rollout.EpisodeResult`.
        trajectory: its path and the obstacles'.
        recovery_steps: the steps the shield flew its recovery function (the monitor had
            predicted a breach, or the hysteresis had not yet handed back) or the performance
            floor's backup, from ``ShieldedPolicy.intervened_at``; empty for an unshielded
            flight.
        interventions: of those, the steps flown on another action than the proposal's (the
            shield's ``interventions`` counter).
    """

    label: str
    result: Any
    trajectory: Trajectory
    recovery_steps: np.ndarray
    interventions: int = 0


def fly_shield_comparison(
    policy: Any,
    scenario: Any,
    seeds: Sequence[int],
    *,
    label: str,
    config: Any = None,
) -> list[tuple[ShieldFlight, ShieldFlight, ShieldFlight]]:
    """Fly the episodes ``seeds`` three times, each in one batch as an evaluation cell flies
    them (so episode ``k`` is the evaluation's episode ``k``): the fixed IFDS planner,
    ``policy`` alone and ``policy`` behind the shield (``config``: a
    :class:`~skyshield.safety.ShieldConfig`, default ``ShieldConfig()``). Returns, per
    episode, ``(planner, policy, shielded policy)``."""
    from skyshield.evaluation.methods import PLANNER, SHIELD_SUFFIX, method_key
    from skyshield.policies import FixedIFDSPlanner
    from skyshield.rollout import rollout
    from skyshield.safety import ShieldConfig, ShieldedPolicy

    seeds = [int(s) for s in seeds]
    shielded = ShieldedPolicy(policy, config if config is not None else ShieldConfig())
    flown = []
    for name, flyer in (
        (PLANNER, FixedIFDSPlanner()),
        (label, policy),
        (label + SHIELD_SUFFIX, shielded),
    ):
        results, trajectories = rollout(flyer, scenario, seeds, capture=True)
        assert trajectories is not None  # captured
        flown.append((name, results, trajectories))
    recovering = np.zeros((len(shielded.intervened_at), len(seeds)), dtype=bool)
    for t, rows in enumerate(shielded.intervened_at):
        recovering[t, rows] = True
    interventions = shielded.episode_stats()["interventions"]
    out = []
    for k in range(len(seeds)):
        flights = []
        for name, results, trajectories in flown:
            is_shielded = method_key(name).shielded
            steps = np.flatnonzero(recovering[:, k]) if is_shielded else np.zeros(0, dtype=int)
            flights.append(
                ShieldFlight(
                    name,
                    results[k],
                    trajectories[k],
                    steps,
                    int(interventions[k]) if is_shielded else 0,
                )
            )
        out.append((flights[0], flights[1], flights[2]))
    return out


#: How :func:`pick_shield_episode` chooses, most telling first.
SHIELD_EPISODE_CHOICES = (
    "the first episode in which the policy alone has a conflict and the shield intervenes "
    "and keeps it conflict-free",
    "the first episode in which the policy alone has a conflict and the shield intervenes",
    "the first episode in which the shield intervenes",
    "the first episode (the shield never intervened)",
)


def pick_shield_episode(
    episodes: Sequence[tuple[ShieldFlight, ShieldFlight, ShieldFlight]],
) -> tuple[int, str]:
    """The episode to draw and why (:data:`SHIELD_EPISODE_CHOICES`, in order): an episode
    that shows what the shield does, chosen by a stated rule, not a typical one."""
    tests = (
        lambda _, alone, shielded: (
            alone.result.conflicts > 0
            and shielded.interventions > 0
            and shielded.result.conflicts == 0
        ),
        lambda _, alone, shielded: alone.result.conflicts > 0 and shielded.interventions > 0,
        lambda _, alone, shielded: shielded.interventions > 0,
    )
    for test, reason in zip(tests, SHIELD_EPISODE_CHOICES, strict=False):
        for k, flights in enumerate(episodes):
            if test(*flights):
                return k, reason
    return 0, SHIELD_EPISODE_CHOICES[-1]


def _runs(steps: np.ndarray) -> list[tuple[int, int]]:
    """Consecutive runs ``(first, last)`` of sorted integer ``steps``."""
    runs: list[tuple[int, int]] = []
    for t in (int(x) for x in steps):
        if runs and t == runs[-1][1] + 1:
            runs[-1] = (runs[-1][0], t)
        else:
            runs.append((t, t))
    return runs


#: Colours of the planner, the policy alone and the shielded policy.
_FLIGHT_STYLES = (
    {"color": "0.35", "lw": 1.4, "ls": ":"},
    {"color": "tab:blue", "lw": 1.8, "ls": "-"},
    {"color": "tab:green", "lw": 2.2, "ls": "-"},
)
_RECOVERY_COLOUR = "darkorange"


def shield_trajectory_figure(
    flights: Sequence[ShieldFlight], path: str | Path, title: str = ""
) -> Path:
    """One episode flown by several flyers (the planner, a policy, the policy shielded):
    left, their 3D paths with the obstacles' paths, each obstacle's protection sphere where
    it came closest to the unshielded policy, conflicts as red crosses and the steps the
    shield flew its recovery as orange dots on the shielded path; right, each flight's gap
    to the nearest protection sphere against time, with the recovery steps shaded."""
    fig = new_figure((13.0, 7.0))
    grid = fig.add_gridspec(1, 2, width_ratios=(1.35, 1.0))
    ax = fig.add_subplot(grid[0], projection="3d")
    side = fig.add_subplot(grid[1])
    reference = flights[1] if len(flights) > 1 else flights[0]
    centres = reference.trajectory.obstacle_centres
    radii = reference.trajectory.radii
    u, v = np.mgrid[0 : 2 * np.pi : 24j, 0 : np.pi : 12j]
    sphere = np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)])
    closest = reference.trajectory.clearance  # (T + 1, N)
    for n in range(centres.shape[1]):
        ax.plot(*centres[:, n].T, ls="--", lw=0.9, color="tab:purple", alpha=0.7)
        k = int(np.argmin(closest[:, n]))
        c, r = centres[k, n], radii[n]
        ax.plot_surface(*(c[:, None, None] + r * sphere), color="tab:purple", alpha=0.12, lw=0)
    ax.plot(
        [],
        [],
        ls="--",
        color="tab:purple",
        label=f"intruder paths (spheres: closest approach to {reference.label})",
    )
    for flight, style in zip(flights, _FLIGHT_STYLES, strict=False):
        pos = flight.trajectory.positions
        r = flight.result
        ax.plot(
            *pos.T,
            **style,
            label=f"{flight.label}: reward {r.total_reward:.1f}, {r.conflicts} conflict"
            f"{'' if r.conflicts == 1 else 's'}, min sep {r.min_separation:+.2f} m",
        )
        gap = flight.trajectory.clearance.min(axis=1)
        side.plot(np.arange(gap.size), gap, **style, label=flight.label)
        inside = gap <= 0.0
        if inside.any():
            ax.scatter(*pos[inside].T, color="red", marker="x", s=22, zorder=5)
            side.scatter(np.flatnonzero(inside), gap[inside], color="red", marker="x", s=16)
        steps = flight.recovery_steps
        if steps.size:
            ax.scatter(
                *pos[steps].T,
                color=_RECOVERY_COLOUR,
                edgecolor="k",
                linewidths=0.2,
                s=10,
                zorder=6,
                label=f"{flight.label}: recovery or floor flown ({steps.size} steps, "
                f"{flight.interventions} changed actions)",
            )
            for i, (start, end) in enumerate(_runs(steps)):
                side.axvspan(
                    start - 0.5,
                    end + 0.5,
                    color=_RECOVERY_COLOUR,
                    alpha=0.25,
                    lw=0,
                    label="shield flying its recovery or floor" if i == 0 else None,
                )
    if any((f.trajectory.clearance <= 0).any() for f in flights):
        ax.scatter([], [], color="red", marker="x", label="in conflict")
    first = flights[0].trajectory
    ax.scatter(*first.positions[0], color="green", marker="^", s=60, label="start")
    ax.scatter(*first.goal, color="gold", edgecolor="k", marker="*", s=160, label="goal")
    everything = np.concatenate(
        [*(f.trajectory.positions for f in flights), centres.reshape(-1, 3), first.goal[None]]
    )
    frame_3d(ax, everything)
    ax.legend(loc="upper center", fontsize=7, bbox_to_anchor=(0.5, 0.0), ncol=2)
    side.axhline(0.0, color="red", lw=1.0, label="protection sphere (conflict below)")
    side.set_xlabel("step")
    side.set_ylabel("gap to the nearest protection sphere (m)")
    side.set_title("Separation over the episode", fontsize=10)
    side.grid(alpha=0.3)
    side.legend(fontsize=8, loc="upper right")
    if title:
        fig.suptitle(title, fontsize=10)
    return save_figure(fig, path)
