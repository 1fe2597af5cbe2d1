"""3D trajectory figures: UAV path, obstacle paths, spheres at closest approach, conflicts."""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from skyshield.io import atomic_write_bytes


@dataclass
class Trajectory:
    """One episode as flown, for plotting.

    Attributes:
        positions: ``(T + 1, 3)`` true UAV positions, from the start on.
        obstacle_centres: ``(T + 1, N, 3)`` obstacle centres at the same instants.
        radii: ``(N,)`` protection radii.
        goal: goal position.
        goal_tolerance: the goal counts as reached within this distance.
        title: figure title.
        commanded: ``(T,)`` the steps flown on a velocity commanded directly (a shield's
            escape) rather than the flow's, or None (none); the figure marks where they
            start.
    """

    positions: np.ndarray
    obstacle_centres: np.ndarray
    radii: np.ndarray
    goal: np.ndarray
    goal_tolerance: float = 0.2
    title: str = ""
    commanded: np.ndarray | None = None

    @property
    def clearance(self) -> np.ndarray:
        """``(T + 1, N)`` distance to each protection sphere (negative inside)."""
        distance = np.linalg.norm(self.positions[:, None, :] - self.obstacle_centres, axis=-1)
        return distance - self.radii


def plot_trajectory(trajectory: Trajectory, figsize: tuple[float, float] = (7.0, 6.0)):
    """A matplotlib figure of ``trajectory`` (Agg canvas; no display needed).

    The UAV path is blue, points inside a protection sphere are red crosses; each obstacle's
    path is dashed, with its sphere drawn where it came closest to the UAV and a line joining
    the two at that instant; the steps flown on a commanded escape velocity are drawn in black
    over the path.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(projection="3d")
    pos, centres = trajectory.positions, trajectory.obstacle_centres
    ax.plot(*pos.T, color="tab:blue", lw=2.0, label="UAV")
    clearance = trajectory.clearance
    inside = (clearance <= 0.0).any(axis=1)
    if inside.any():
        ax.scatter(*pos[inside].T, color="red", marker="x", s=25, label="in conflict")
    if trajectory.commanded is not None and trajectory.commanded.any():
        escape = np.flatnonzero(trajectory.commanded) + 1  # the positions those steps reached
        ax.scatter(*pos[escape].T, color="black", marker=".", s=10, label="escape velocity")
    u, v = np.mgrid[0 : 2 * np.pi : 24j, 0 : np.pi : 12j]
    sphere = np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)])
    colours = ["tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink", "tab:olive"]
    for n in range(centres.shape[1]):
        colour = colours[n % len(colours)]
        ax.plot(*centres[:, n].T, ls="--", lw=1.0, color=colour)
        k = int(np.argmin(clearance[:, n]))
        c, r = centres[k, n], trajectory.radii[n]
        ax.plot_surface(*(c[:, None, None] + r * sphere), color=colour, alpha=0.25, lw=0)
        ax.plot(*np.stack([c, pos[k]]).T, color=colour, lw=0.8)
        ax.scatter(*pos[k], color=colour, s=12)
        ax.plot(
            [],
            [],
            ls="--",
            color=colour,
            label=f"obstacle {n + 1} (closest {clearance[k, n]:+.2f} m at step {k})",
        )
    ax.scatter(*pos[0], color="green", marker="^", s=60, label="start")
    ax.scatter(*trajectory.goal, color="gold", edgecolor="k", marker="*", s=160, label="goal")
    everything = np.concatenate([pos, centres.reshape(-1, 3), trajectory.goal[None]])
    frame_3d(ax, everything)
    ax.legend(loc="upper left", fontsize=7)
    if trajectory.title:
        ax.set_title(trajectory.title, fontsize=9)
    fig.tight_layout()
    return fig


def frame_3d(ax, points: np.ndarray, pad: float = 1.0) -> None:
    """Limits of a 3D axes around ``(n, 3)`` points (``pad`` metres either side), labels in
    metres and true proportions."""
    low, high = points.min(axis=0) - pad, points.max(axis=0) + pad
    ax.set(
        xlim=(low[0], high[0]),
        ylim=(low[1], high[1]),
        zlim=(low[2], high[2]),
        xlabel="x (m)",
        ylabel="y (m)",
        zlabel="z (m)",
    )
    ax.set_box_aspect(high - low)


def new_figure(figsize: tuple[float, float] = (7.0, 4.5)):
    """A matplotlib Figure with its own Agg canvas and constrained layout (no pyplot state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def figure_to_rgb(fig) -> np.ndarray:
    """The figure's pixels as an ``(H, W, 3)`` uint8 array."""
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


def save_figure(fig, path: str | Path) -> Path:
    """Save ``fig`` as PNG (or the format of the suffix), atomically."""
    path = Path(path)
    buffer = io.BytesIO()
    fig.savefig(buffer, format=path.suffix.lstrip(".") or "png", dpi=fig.dpi)
    return atomic_write_bytes(path, buffer.getvalue())
