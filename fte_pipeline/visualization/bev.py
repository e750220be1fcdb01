"""Bird's-eye-view pictures of canonical scenes and candidate trajectories (matplotlib, headless).

Everything is drawn in the ego rear-axle frame at t0 with x forward pointing **up** and y left
pointing **left**, the way a driver looks at the road.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon as MplPolygon  # noqa: E402

from fte_pipeline.scene.datatypes import AGENT_T0_INDEX, AGENT_TYPES, MapLayer, Scene  # noqa: E402

_AGENT_COLORS = {"vehicle": "#1f77b4", "pedestrian": "#d62728", "bicycle": "#9467bd"}
_STATIC_COLOR = "#ff7f0e"


def _to_plot(xy: np.ndarray) -> np.ndarray:
    """Ego frame (x fwd, y left) -> plot axes (horizontal = -y, vertical = x)."""
    return np.stack([-xy[..., 1], xy[..., 0]], axis=-1)


def box_corners(center: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    """(..., 4, 2) corners (front-left, rear-left, rear-right, front-right) of oriented boxes."""
    c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
    dx = np.array([0.5, -0.5, -0.5, 0.5]) * np.asarray(length)[..., None]
    dy = np.array([0.5, 0.5, -0.5, -0.5]) * np.asarray(width)[..., None]
    x = center[..., 0:1] + c * dx - s * dy
    y = center[..., 1:2] + s * dx + c * dy
    return np.stack([x, y], axis=-1)


def plot_scene(
    scene: Scene,
    trajectories: np.ndarray | None = None,
    ax: plt.Axes | None = None,
    extent: float = 40.0,
    colors: Sequence[str] | str | None = None,
    title: str | None = None,
    show_gt: bool = True,
    show_route: bool = True,
) -> plt.Axes:
    """Draws map, agents at t0, the ego box, its GT future, the route and optional trajectories.

    Args:
        scene: the canonical scene.
        trajectories: (K, 8, 3) candidate trajectories in the ego frame, or None.
        extent: half-width of the view in metres (the view spans [-extent/2, extent] forward).
        colors: one color for all candidates or one per candidate (default: a colormap).
    """
    if ax is None:
        _, ax = plt.subplots(figsize=(6, 6))
    m = scene.map
    for i in m.areas_of(*[layer for layer in MapLayer if layer not in (MapLayer.CROSSWALK, MapLayer.LANE, MapLayer.LANE_CONNECTOR)]):
        ring = m.area_polygons[i]
        if len(ring) >= 3:
            ax.add_patch(MplPolygon(_to_plot(ring), closed=True, fc="#e8e8e8", ec="#c8c8c8", lw=0.5, zorder=0))
    for i in m.areas_of(MapLayer.CROSSWALK):
        ring = m.area_polygons[i]
        if len(ring) >= 3:
            ax.add_patch(MplPolygon(_to_plot(ring), closed=True, fc="none", ec="#8c8c8c", lw=0.6, hatch="////", zorder=1))
    for i in range(m.num_lanes):
        line = m.lane_centerlines[i]
        if len(line) >= 2:
            p = _to_plot(line)
            style = ":" if m.lane_is_intersection[i] else "--"
            ax.plot(p[:, 0], p[:, 1], style, color="#a0a0a0", lw=0.6, zorder=1)
    if show_route and len(scene.route.centerline) >= 2:
        p = _to_plot(scene.route.centerline[:, :2])
        ax.plot(p[:, 0], p[:, 1], color="#2ca02c", lw=4, alpha=0.25, zorder=2, label=f"route ({scene.route.source})")
    agents = scene.agents
    if len(agents):
        valid = agents.valid[:, AGENT_T0_INDEX]
        poses = agents.poses[valid, AGENT_T0_INDEX]
        corners = box_corners(poses[:, :2], poses[:, 2], agents.sizes[valid, 0], agents.sizes[valid, 1])
        for t, c in zip(agents.types[valid], corners):
            color = _AGENT_COLORS.get(str(t), _STATIC_COLOR) if str(t) in AGENT_TYPES else _STATIC_COLOR
            ax.add_patch(MplPolygon(_to_plot(c), closed=True, fc=color, ec="k", lw=0.4, alpha=0.8, zorder=3))
    ego = scene.ego
    center = np.array([ego.rear_axle_to_center, 0.0])
    ego_box = box_corners(center, np.array(0.0), ego.size[0], ego.size[1])
    ax.add_patch(MplPolygon(_to_plot(ego_box), closed=True, fc="#2ca02c", ec="k", lw=0.8, zorder=5))
    hist = _to_plot(ego.history_poses[:, :2])
    ax.plot(hist[:, 0], hist[:, 1], "o-", color="#555555", ms=2, lw=1, zorder=4)
    if trajectories is not None and len(trajectories):
        traj = np.asarray(trajectories)
        if colors is None:
            cmap = plt.get_cmap("viridis")
            colors = [cmap(i / max(len(traj) - 1, 1)) for i in range(len(traj))]
        elif isinstance(colors, str):
            colors = [colors] * len(traj)
        for t, col in zip(traj, colors):
            p = _to_plot(np.concatenate([[[0.0, 0.0]], t[:, :2]]))
            ax.plot(p[:, 0], p[:, 1], "-", color=col, lw=1.0, alpha=0.8, zorder=6)
    if show_gt:
        gt = _to_plot(np.concatenate([[[0.0, 0.0]], ego.future_poses[:, :2]]))
        ax.plot(gt[:, 0], gt[:, 1], "o-", color="#d62728", ms=3, lw=1.8, zorder=7, label="human GT")
    ax.set_xlim(-extent, extent)
    ax.set_ylim(-extent / 2, extent * 1.5)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title or f"{scene.source} {scene.token} [{ego.command_name}]", fontsize=8)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="lower right", fontsize=6)
    return ax


def save_scene_png(path: str | Path, scene: Scene, trajectories: np.ndarray | None = None, dpi: int = 100, **kwargs) -> Path:
    """Writes :func:`plot_scene` as a PNG file."""
    fig, ax = plt.subplots(figsize=(6, 6))
    plot_scene(scene, trajectories, ax=ax, **kwargs)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def scene_png_bytes(scene: Scene, trajectories: np.ndarray | None = None, dpi: int = 80, **kwargs) -> bytes:
    """:func:`plot_scene` rendered to PNG bytes (for reports and datasets)."""
    fig, ax = plt.subplots(figsize=(5, 5))
    plot_scene(scene, trajectories, ax=ax, **kwargs)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    return buf.getvalue()
