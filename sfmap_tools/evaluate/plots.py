"""Map figures: frames in ENU (or on latitude/longitude axes), coloured by session, with view
directions, like the paper's multi-session mapping figure; two maps side by side.

matplotlib is an optional dependency (extra ``plot``); :func:`require_matplotlib` says how to
install it when it is missing.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from sfmap_format import SfMap
from sfmap_format.geodesy import enu2geodetic

from ..common.errors import ToolError
from ..georef.horizontal import ENU, HorizontalPlane, horizontal_plane

__all__ = ["PlotUnavailableError", "plot_maps", "require_matplotlib", "save_png"]


class PlotUnavailableError(ToolError, RuntimeError):
    """matplotlib is not installed."""


def require_matplotlib() -> Any:
    try:
        import matplotlib
    except ImportError:
        raise PlotUnavailableError("plots need matplotlib: pip install 'sfmap[plot]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _draw(ax: Any, sfmap: SfMap, geographic: bool, arrow_m: float | None) -> None:
    frames = sfmap.frames
    positions = frames.t_world_cam
    if arrow_m is None:  # 4 m; a map of unknown scale: a twentieth of its extent
        extent = float(np.ptp(positions, axis=0).max()) if len(positions) else 0.0
        arrow_m = 4.0 if sfmap.datum.is_metric else 0.05 * extent
    # View direction: the camera z axis projected on the horizontal plane.
    axes = frames.T_world_cam[:, :3, 2]
    if geographic and sfmap.datum.is_geodetic:
        lat, lon, _ = enu2geodetic(positions, *sfmap.datum.origin)
        tip_lat, tip_lon, _ = enu2geodetic(positions + arrow_m * axes, *sfmap.datum.origin)
        x, y, dx, dy = lon, lat, tip_lon - lon, tip_lat - lat
        ax.set_xlabel("longitude (deg)")
        ax.set_ylabel("latitude (deg)")
        ax.set_aspect(1 / np.cos(np.radians(sfmap.datum.origin_lat_deg)))
    else:
        plane = _plane(frames.T_world_cam, sfmap.datum.is_geodetic)
        (x, y), (dx, dy) = plane.project(positions).T, arrow_m * plane.project(axes).T
        unit = "m" if sfmap.datum.is_metric else "map units"
        ax.set_xlabel(f"east ({unit})" if sfmap.datum.is_geodetic else f"horizontal 1 ({unit})")
        ax.set_ylabel(f"north ({unit})" if sfmap.datum.is_geodetic else
                      f"horizontal 2 ({unit}; up from {plane.source})")
        ax.set_aspect("equal")
    sessions = sorted(set(frames.session_id.astype(str)))
    colours = [f"C{k % 10}" for k in range(len(sessions))]
    for session, colour in zip(sessions, colours):
        rows = frames.session_id.astype(str) == session
        ax.quiver(x[rows], y[rows], dx[rows], dy[rows], color=colour, angles="xy",
                  scale_units="xy", scale=1, width=0.003, alpha=0.8)
        ax.scatter(x[rows], y[rows], s=6, color=colour, label=f"{session} ({rows.sum()})")
    # quiver does not widen the axes to its arrows: the view lines at the edges were cut off
    ax.update_datalim(np.column_stack([x + dx, y + dy]))
    ax.autoscale_view()
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"{sfmap.path.name}: {len(sfmap)} frames")
    ax.grid(True, alpha=0.3)


def _plane(T_world_cam: Any, geodetic: bool) -> HorizontalPlane:
    """The map's horizontal plane; a local map whose up axis cannot be told is drawn in its
    x-y plane (and says so)."""
    try:
        return horizontal_plane(T_world_cam, geodetic)
    except ValueError:
        return HorizontalPlane(ENU.axes, ENU.up, "none found: the map's x-y plane")


def save_png(figure: Any, output: str | os.PathLike[str], dpi: int = 150,
             overwrite: bool = False) -> Path:
    """Render a matplotlib figure to PNG and write it atomically; closes the figure."""
    import io

    import matplotlib.pyplot as plt

    from sfmap_format.writer import write_atomically

    buffer = io.BytesIO()
    figure.tight_layout()
    figure.savefig(buffer, format="png", dpi=dpi)
    plt.close(figure)
    return write_atomically(output, buffer.getvalue(), overwrite=overwrite)


def plot_maps(maps: list[SfMap], output: str | os.PathLike[str], geographic: bool = False,
              arrow_m: float | None = None, dpi: int = 150, overwrite: bool = False) -> Path:
    """Write a PNG with one panel per map (side by side); returns its path. ``arrow_m``:
    the view-direction arrows' length (default 4 m, or 5 % of a scale-unknown map's
    extent)."""
    plt = require_matplotlib()
    figure, panels = plt.subplots(1, len(maps), figsize=(7 * len(maps), 6), squeeze=False)
    for ax, sfmap in zip(panels[0], maps):
        _draw(ax, sfmap, geographic, arrow_m)
    return save_png(figure, output, dpi, overwrite)
