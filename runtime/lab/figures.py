"""Report pictures drawn with matplotlib (Agg; the lab's plotting, never on the robot): maps with
axes in metres and colour bars with units, the path against the truth (the paper's Fig. 10),
histograms of loop timing and the perception stages.

Maps are (nx, ny) grids indexed [ix, iy] with cell centres at origin + cell·index; they are drawn
with +x (the walking direction) to the right and +y up, NaN (unknown) in grey."""
from __future__ import annotations

from pathlib import Path

import numpy as np

DPI = 110
UNKNOWN = "#b0b0b0"


def _plt():
    try:
        import matplotlib
    except ImportError:
        raise RuntimeError("figures need matplotlib: pip install 'rockstep[viz]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _truth_grid(terrain, shape, cell_m, origin_xy) -> np.ndarray:
    X, Y = np.meshgrid(origin_xy[0] + cell_m * np.arange(shape[0]),
                       origin_xy[1] + cell_m * np.arange(shape[1]), indexing="ij")
    return terrain.height_at(X, Y)


def _extent(shape, cell_m, origin_xy):
    """imshow extent of a grid: the outer edges of its cells, metres."""
    x0, y0 = origin_xy[0] - cell_m / 2, origin_xy[1] - cell_m / 2
    return (x0, x0 + shape[0] * cell_m, y0, y0 + shape[1] * cell_m)


def _map(ax, fig, grid: np.ndarray, cell_m: float, origin_xy, vmin: float, vmax: float,
         unit_label: str, scale: float = 1.0, cmap: str = "viridis", title: str = ""):
    """One map in world coordinates with its colour bar (values × scale, in unit_label)."""
    plt = _plt()
    cm = plt.get_cmap(cmap).with_extremes(bad=UNKNOWN)
    im = ax.imshow(np.ma.masked_invalid(grid.T * scale), origin="lower", cmap=cm,
                   vmin=vmin * scale, vmax=vmax * scale, extent=_extent(grid.shape, cell_m, origin_xy),
                   interpolation="nearest", aspect="equal")
    ax.set_xlabel("x [m]  (+x: walking direction →)")
    ax.set_ylabel("y [m]")
    if title:
        ax.set_title(title, fontsize=10)
    fig.colorbar(im, ax=ax, label=unit_label, fraction=0.046, pad=0.02)
    return im


def _range(a: np.ndarray, fallback=(0.0, 1.0)) -> tuple[float, float]:
    f = a[np.isfinite(a)]
    if f.size == 0:
        return fallback
    lo, hi = float(f.min()), float(f.max())
    return (lo, hi) if hi > lo else (lo, lo + 1e-3)


def _save(fig, path: Path) -> Path:
    fig.savefig(str(path), dpi=DPI)
    _plt().close(fig)
    return path


def map_vs_truth(path: Path, heights: np.ndarray, measured: np.ndarray, terrain, cell_m: float,
                 origin_xy, scale: int = 2) -> Path:
    """Three panels: true heights, the robot's map (measured + filled; grey = unknown, filled
    cells hatched in outline), and the error on known cells (mm)."""
    plt = _plt()
    truth = _truth_grid(terrain, heights.shape, cell_m, origin_xy)
    lo, hi = _range(truth)
    filled = np.isfinite(heights) & ~np.isfinite(measured)
    err = np.abs(heights - truth)
    aspect = heights.shape[1] / heights.shape[0]
    fig, axes = plt.subplots(3, 1, figsize=(8.5, 3 * (1.1 + 7 * aspect)), constrained_layout=True)
    _map(axes[0], fig, truth, cell_m, origin_xy, lo, hi, "height [mm]", 1e3, title="true height")
    _map(axes[1], fig, heights, cell_m, origin_xy, lo, hi, "height [mm]", 1e3,
         title=f"onboard map: measured + filled by Fill-Terrain (contour: filled cells, "
               f"{int(filled.sum())}); grey: unknown")
    if filled.any():
        ext = _extent(heights.shape, cell_m, origin_xy)
        axes[1].contour(filled.T.astype(float), levels=[0.5], colors="white", linewidths=0.6,
                        origin="lower", extent=ext)
    known = np.isfinite(err)
    rmse = float(np.sqrt(np.mean(err[known] ** 2))) if known.any() else float("nan")
    _map(axes[2], fig, err, cell_m, origin_xy, 0.0, 0.02, "|map − truth| [mm] (20 mm and above: "
         "top colour)", 1e3, cmap="magma",
         title=f"error on known cells: RMSE {rmse * 1e3:.2f} mm on {int(known.sum())} cells")
    return _save(fig, path)


def path_figure(path: Path, terrain, est_xy: np.ndarray, true_xy: np.ndarray, cell_m: float,
                origin_xy, shape, scale: int = 2) -> Path:
    """The true path (white) and the estimated path (red) over the true height map; jumps in the
    estimate are where an ICP correction was blended in."""
    plt = _plt()
    truth = _truth_grid(terrain, shape, cell_m, origin_xy)
    lo, hi = _range(truth)
    fig, ax = plt.subplots(figsize=(9, 1.6 + 7.5 * shape[1] / shape[0]), constrained_layout=True)
    _map(ax, fig, truth, cell_m, origin_xy, lo, hi, "true height [mm]", 1e3,
         cmap="cividis", title="body path: true and estimated")
    est_xy, true_xy = np.asarray(est_xy).reshape(-1, 2), np.asarray(true_xy).reshape(-1, 2)
    if len(true_xy):
        import matplotlib.patheffects as pe
        edge = [pe.Stroke(linewidth=3.6, foreground="black"), pe.Normal()]
        ax.plot(true_xy[:, 0], true_xy[:, 1], "-", color="white", lw=2.2, label="true",
                path_effects=edge)
        ax.plot(*true_xy[0], "o", color="white", mec="black", ms=6, label="start")
    if len(est_xy):
        ax.plot(est_xy[:, 0], est_xy[:, 1], "-", color="#e0281e", lw=1.2, label="estimated")
    if len(true_xy) and len(est_xy):
        e = np.linalg.norm(est_xy[-1] - true_xy[-1])
        ax.set_title(f"body path: true and estimated (final error {e * 1e3:.1f} mm)", fontsize=10)
    if len(true_xy) or len(est_xy):
        # below the axes, never over the map
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=3, fontsize=9,
                  frameon=False)
    return _save(fig, path)


def terrain_png(path: Path, heights: np.ndarray, cell_m: float, origin_xy, height_m: float,
                title: str) -> Path:
    """A terrain board's heights, 0 .. height_m, with axes in metres."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 1.2 + 5.5 * heights.shape[1] / heights.shape[0]),
                           constrained_layout=True)
    _map(ax, fig, heights, cell_m, origin_xy, 0.0, height_m, "height [mm]", 1e3, title=title)
    return _save(fig, path)


def tail_bins(v: np.ndarray, bins: int, top_pct: float = 99.9):
    """Counts of v in `bins` equal bins over [min(0, v), p{top_pct}], and the values above (the tail,
    shown apart, never folded into the last bin)."""
    lo = min(0.0, float(v.min()))
    hi = max(float(np.percentile(v, top_pct)), lo + 1e-9)
    counts, edges = np.histogram(v[v <= hi], bins=bins, range=(lo, hi))
    return counts, edges, v[v > hi]


def histogram(path: Path, values_s: np.ndarray, title: str, bins: int = 40,
              w: int = 640, h: int = 300) -> Path:
    """Durations in µs: log-count bars up to p99.9, the values beyond it in a bar of their own
    (labelled with their count and the maximum), p50 and p99 marked."""
    plt = _plt()
    v = np.asarray(values_s, float) * 1e6
    v = v[np.isfinite(v)]
    if v.size == 0:
        v = np.zeros(1)
    p50, p99, vmax = np.percentile(v, 50), np.percentile(v, 99), v.max()
    counts, edges, tail = tail_bins(v, bins)
    hi = edges[-1]
    fig, ax = plt.subplots(figsize=(w / DPI * 1.2, h / DPI * 1.4), constrained_layout=True)
    width = edges[1] - edges[0]
    ax.bar(edges[:-1], counts, width=width, align="edge", color="#2c6fb0", label=f"n = {v.size}")
    if tail.size:
        ax.bar(hi + width, tail.size, width=width, align="edge", color="#d0492a",
               label=f"{tail.size} above p99.9 = {hi:.0f} µs (max {vmax:.0f} µs)")
        ax.set_xlim(edges[0], hi + 2.5 * width)
    else:
        ax.set_xlim(edges[0], hi + width)
    ax.set_yscale("log")
    ax.set_ylim(0.8, max(counts.max() if counts.size else 1, tail.size, 1) * 2.0)
    ax.axvline(p50, color="k", ls="--", lw=1, label=f"p50 {p50:.0f} µs")
    ax.axvline(min(p99, hi), color="k", ls=":", lw=1, label=f"p99 {p99:.0f} µs")
    ax.set_xlabel("µs")
    ax.set_ylabel("count (log)")
    ax.set_title(f"{title}: p50 {p50:.0f} µs, p99 {p99:.0f} µs, max {vmax:.0f} µs", fontsize=10)
    ax.legend(fontsize=8, loc="upper right")
    return _save(fig, path)


def stage_bars(path: Path, stages: dict, title: str, w: int = 640) -> Path:
    """Horizontal bars of each stage's p50 (filled) and p95 (outline), in ms."""
    plt = _plt()
    names = list(stages)
    fig, ax = plt.subplots(figsize=(w / DPI * 1.2, 1.2 + 0.32 * max(len(names), 1)),
                           constrained_layout=True)
    y = np.arange(len(names))
    p50 = np.array([stages[n]["p50_s"] for n in names]) * 1e3
    p95 = np.array([stages[n]["p95_s"] for n in names]) * 1e3
    ax.barh(y, p95, color="none", edgecolor="#1d5e1d", label="p95")
    ax.barh(y, p50, color="#5aa05a", label="p50")
    for yi, a, b in zip(y, p50, p95):
        ax.text(b, yi, f" {a:.1f} / {b:.1f}", va="center", fontsize=8)
    ax.set_yticks(y, names, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlim(0, max(p95.max() if p95.size else 1.0, 1e-6) * 1.25)
    ax.set_xlabel("ms")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8, loc="lower right")
    return _save(fig, path)


def footholds_on_cost(path: Path, cost: np.ndarray, feet_xy: np.ndarray, cell_m: float, origin_xy,
                      scale: int = 2) -> Path:
    """Stance footholds (red dots) over the cost map (0 .. 1; grey unknown)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 1.6 + 7.5 * cost.shape[1] / cost.shape[0]),
                           constrained_layout=True)
    _map(ax, fig, cost, cell_m, origin_xy, 0.0, 1.0, "cost (0: best, 1: worst)", cmap="gray",
         title="stance footholds over the cost map")
    pts = np.asarray(feet_xy).reshape(-1, 2)
    if len(pts):
        ax.plot(pts[:, 0], pts[:, 1], "o", color="#e0281e", ms=2.5)
    return _save(fig, path)
