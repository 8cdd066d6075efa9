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
         unit_label: str, scale: float = 1.0, cmap: str = "viridis", title: str = "",
         unknown: str = UNKNOWN, colorbar: bool = True, under: str | None = None,
         over: str | None = None):
    """One map in world coordinates with its colour bar (values × scale, in unit_label). Values
    outside vmin .. vmax are not folded into the end colours unannounced: the colour bar grows a
    triangle at that end (extend), in the colour `under`/`over` paints them with (default: the
    cmap's own end colour); +inf cells are white."""
    plt = _plt()
    cm = plt.get_cmap(cmap).with_extremes(bad=unknown, under=under, over=over)
    g = np.asarray(grid, float)
    im = ax.imshow(np.ma.masked_invalid(g.T * scale), origin="lower", cmap=cm,
                   vmin=vmin * scale, vmax=vmax * scale, extent=_extent(g.shape, cell_m, origin_xy),
                   interpolation="nearest", aspect="equal")
    inf = np.isposinf(g)
    if inf.any():
        from matplotlib.colors import ListedColormap
        ax.imshow(np.ma.masked_where(~inf.T, np.ones(g.T.shape)), origin="lower",
                  cmap=ListedColormap(["white"]), extent=_extent(g.shape, cell_m, origin_xy),
                  interpolation="nearest", aspect="equal")
    ax.set_xlabel("x [m]  (+x: walking direction →)")
    ax.set_ylabel("y [m]")
    if title:
        ax.set_title(title, fontsize=10)
    if colorbar:
        fig.colorbar(im, ax=ax, label=unit_label, fraction=0.046, pad=0.02,
                     extend=_extend([g], vmin, vmax))
    return im


def _extend(grids, vmin: float, vmax: float) -> str:
    """The colour bar's extend for values beyond vmin .. vmax in any of grids (inf aside)."""
    f = [a[np.isfinite(a)] for a in (np.asarray(g, float) for g in grids)]
    f = np.concatenate(f) if f else np.zeros(0)
    lo, hi = bool(f.size and f.min() < vmin), bool(f.size and f.max() > vmax)
    return {(False, False): "neither", (True, False): "min", (False, True): "max",
            (True, True): "both"}[(lo, hi)]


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


def _png_bytes(fig) -> bytes:
    import io
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    _plt().close(fig)
    return buf.getvalue()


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


def map_over_truth(path: Path, truth: np.ndarray, heights: np.ndarray, cell_m: float,
                   origin_xy) -> Path:
    """`rockstep map`'s map.png: the true heights above, the fused map below (grey: unknown), on
    one height scale spanning both (mm)."""
    plt = _plt()
    lo, hi = _range(np.r_[np.ravel(truth), np.ravel(heights)])
    aspect = truth.shape[1] / truth.shape[0]
    fig, axes = plt.subplots(2, 1, figsize=(8.5, 2 * (1.1 + 7 * aspect)), constrained_layout=True)
    _map(axes[0], fig, truth, cell_m, origin_xy, lo, hi, "height [mm]", 1e3, title="true height")
    known = np.isfinite(heights)
    _map(axes[1], fig, heights, cell_m, origin_xy, lo, hi, "height [mm]", 1e3,
         title=f"fused map: {int(known.sum())} known cells ({known.mean() * 100:.0f} % of the "
               f"grid); grey: unknown")
    return _save(fig, path)


def paths_and_errors(path: Path, heights: np.ndarray, cell_m: float, origin_xy,
                     paths: dict, errors_mm: dict, x_m: np.ndarray) -> Path:
    """`rockstep map`'s paths.png (the paper's Fig. 10): the paths {label: (n, 2) xy} over the
    fused map (grey levels, mm; unknown in tan), and below each estimate's position error
    {label: (n,) mm} against the true x of its frame, on a square-root scale so that millimetres
    stay readable beside centimetres."""
    plt = _plt()
    lo, hi = _range(heights)
    aspect = heights.shape[1] / heights.shape[0]
    fig, (ax, ex) = plt.subplots(2, 1, figsize=(8.5, 1.1 + 7 * aspect + 3.0),
                                 height_ratios=(7 * aspect + 0.6, 2.4), constrained_layout=True)
    _map(ax, fig, heights, cell_m, origin_xy, lo, hi, "map height [mm]", 1e3, cmap="gray",
         unknown="#e3cf9f", title="paths over the fused map (tan: unknown)")
    import matplotlib.patheffects as pe
    colours = ["#16b016", "#1f5fff", "#e0281e", "#a040c0"]
    # the first path (the truth) widest and underneath, so that an estimate on it stays visible
    for k, ((name, xy), colour) in enumerate(zip(paths.items(), colours)):
        xy = np.asarray(xy).reshape(-1, 2)
        lw = 3.4 if k == 0 else 1.3
        ax.plot(xy[:, 0], xy[:, 1], "-", color=colour, lw=lw, label=name, zorder=3 + k,
                path_effects=[pe.Stroke(linewidth=lw + 1.4, foreground="white"), pe.Normal()])
    first = np.asarray(next(iter(paths.values()))).reshape(-1, 2) if paths else np.zeros((0, 2))
    if len(first):
        ax.plot(*first[0], "o", color="white", mec="black", ms=5, label="start", zorder=9)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.22), ncol=4, fontsize=9, frameon=False)
    x = np.asarray(x_m, float)
    top = 10.0
    for (name, e), colour in zip(errors_mm.items(), colours[1:]):
        e = np.asarray(e, float)
        top = max(top, float(np.nanmax(e)) if e.size else 0.0)
        ex.plot(x, e, "-", color=colour, lw=1.3, label=f"{name}: ends at {e[-1]:.1f} mm")
    ex.set_yscale("function", functions=(lambda v: np.sqrt(np.clip(v, 0, None)), np.square))
    ex.set_ylim(0, top * 1.08)
    ticks = [t for t in (1, 2, 5, 10, 20, 30, 40, 50, 100, 150, 200, 300, 500) if t <= top * 1.08]
    ex.set_yticks([0] + ticks)
    ex.axhline(10.0, color="0.5", lw=0.8, ls=":")
    ex.grid(True, axis="y", color="0.88", lw=0.6)
    if x.size:
        ex.set_xlim(x[0], x[-1] if x[-1] > x[0] else x[0] + 1e-3)
    ex.set_xlabel("true x of the frame [m]")
    ex.set_ylabel("position error [mm]\n(square-root scale)")
    ex.set_title("position error along the crawl", fontsize=10)
    ex.legend(fontsize=8, loc="upper left")
    return _save(fig, path)


def fill_panels(panels: list, cell_m: float, origin_xy, vmin: float, vmax: float,
                outline: np.ndarray | None = None, title: str = "", outline_label: str = "") -> bytes:
    """PNG bytes of up to four height maps [(grid, title)] in a 2×2 grid on one height scale
    vmin .. vmax (m, shown in mm; grey: NaN, white: +inf; below vmin pink, above vmax orange, as
    the colour bar's end triangles show), the boundary of `outline` (a bool mask) drawn in red on
    each (eval-terrain's Fig. 7)."""
    plt = _plt()
    aspect = panels[0][0].shape[1] / panels[0][0].shape[0]
    rows = (len(panels) + 1) // 2
    fig, axes = plt.subplots(rows, 2, figsize=(10.5, 0.5 + rows * (0.8 + 3.9 * aspect)),
                             constrained_layout=True, squeeze=False)
    ext = _extent(panels[0][0].shape, cell_m, origin_xy)
    im = None
    for ax, (grid, name) in zip(axes.flat, panels):
        im = _map(ax, fig, grid, cell_m, origin_xy, vmin, vmax, "", 1e3, title=name, colorbar=False,
                  under="#ff70d0", over="#ff8c00")
        if outline is not None and outline.any():
            ax.contour(outline.T.astype(float), levels=[0.5], colors="#ff2020", linewidths=0.7,
                       origin="lower", extent=ext)
    for ax in axes.flat[len(panels):]:
        ax.set_axis_off()
    label = "height [mm]" + (f"  (red outline: {outline_label})" if outline_label else "")
    fig.colorbar(im, ax=axes, label=label, fraction=0.03, pad=0.01,
                 extend=_extend([g for g, _ in panels], vmin, vmax))
    if title:
        fig.suptitle(title, fontsize=11)
    return _png_bytes(fig)
