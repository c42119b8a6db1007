"""Figures for reports: disparity and error maps, sparsification plots, panel grids.

matplotlib is imported lazily inside the functions and only its object API with the Agg
canvas is used (no ``pyplot``, no global state, no display needed).

Every plotting function takes ``path=None``: with a path it saves a PNG there and returns the
path (a :class:`pathlib.Path`); without one it returns the matplotlib ``Figure`` (turn it into
an HTML-embeddable string with :func:`fig_to_base64_png`). ``size_px=(width, height)`` fixes the
PNG size in pixels (default: from the image's aspect ratio, 640 px wide per panel).
Invalid pixels (NaN, or False in ``valid``) are drawn grey.
"""
from __future__ import annotations

import base64
import io
import math
from pathlib import Path
from typing import Sequence

import numpy as np

from cststereo.errors import InputError

DPI = 100
PANEL_WIDTH_PX = 640
PANEL_KINDS = ("image", "disparity", "error", "confidence", "mask")
_CMAPS = {"disparity": "magma", "error": "inferno", "confidence": "viridis", "mask": "gray"}
_INVALID_GREY = "0.55"


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------
def _np(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _map2d(x, name: str) -> np.ndarray:
    """H,W float64 from H,W / 1,H,W / 1,1,H,W."""
    a = _np(x)
    while a.ndim > 2 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != 2:
        raise InputError(f"{name}: expected an H,W map, got shape {a.shape}")
    return a.astype(np.float64)


def _rgb(x, name: str) -> np.ndarray:
    """H,W,3 uint8 from 3,H,W or H,W,3 (0..255, float or uint8) or H,W gray."""
    a = _np(x)
    while a.ndim > 3 and a.shape[0] == 1:
        a = a[0]
    if a.ndim == 3 and a.shape[0] == 3 and a.shape[-1] != 3:
        a = np.transpose(a, (1, 2, 0))
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    if a.ndim != 3 or a.shape[-1] != 3:
        raise InputError(f"{name}: expected an image 3,H,W or H,W,3, got shape {a.shape}")
    return np.clip(np.nan_to_num(a.astype(np.float64)), 0, 255).astype(np.uint8)


def _new_figure(size_px: tuple[int, int]):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    w, h = (int(v) for v in size_px)
    if w <= 0 or h <= 0:
        raise InputError(f"size_px must be positive, got {size_px}")
    fig = Figure(figsize=(w / DPI, h / DPI), dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def _tight_maps(fig, right: float = 0.95) -> None:
    """Small margins for grids of image panels (the PNG size stays as requested)."""
    fig.subplots_adjust(left=0.02, right=right, bottom=0.03, top=0.92, wspace=0.12, hspace=0.18)


def _finish(fig, path):
    """Save ``fig`` to ``path`` (PNG) and return the path, or return ``fig`` when path is None."""
    if path is None:
        return fig
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, format="png", dpi=DPI)
    return out


def _cmap(kind: str):
    import matplotlib

    cmap = matplotlib.colormaps[_CMAPS[kind]].copy()
    cmap.set_bad(_INVALID_GREY)
    return cmap


def _masked(a: np.ndarray, valid=None) -> np.ma.MaskedArray:
    bad = ~np.isfinite(a)
    if valid is not None:
        v = _map2d(valid, "valid").astype(bool)
        if v.shape != a.shape:
            raise InputError(f"valid {v.shape} and map {a.shape} sizes differ")
        bad |= ~v
    return np.ma.masked_array(np.where(bad, 0.0, a), mask=bad)


def _default_size(h: int, w: int, ncols: int = 1, nrows: int = 1, extra_h: int = 60) -> tuple[int, int]:
    """PANEL_WIDTH_PX per column, panel height from the aspect ratio plus room for a title."""
    panel_h = max(1, round(PANEL_WIDTH_PX * h / max(w, 1)))
    return PANEL_WIDTH_PX * ncols, (panel_h + extra_h) * nrows


def _show_map(fig, ax, a, *, kind: str, vmin: float, vmax: float, title: str | None,
              valid=None, colorbar: bool = True, label: str | None = None) -> None:
    im = ax.imshow(_masked(a, valid), cmap=_cmap(kind), vmin=vmin, vmax=vmax, interpolation="nearest")
    ax.set_axis_off()
    if title:
        ax.set_title(title, fontsize=10)
    if colorbar:
        cb = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
        if label:
            cb.set_label(label, fontsize=8)
        cb.ax.tick_params(labelsize=7)


# ----------------------------------------------------------------------------------------------
# public figures
# ----------------------------------------------------------------------------------------------
def disparity_figure(disp, vmin: float, vmax: float, title: str = "", *, valid=None, path=None,
                     size_px: tuple[int, int] | None = None):
    """One disparity map (H,W px) on the FIXED range [vmin, vmax] with a colour bar."""
    d = _map2d(disp, "disp")
    fig = _new_figure(size_px or _default_size(*d.shape))
    ax = fig.add_subplot(1, 1, 1)
    _show_map(fig, ax, d, kind="disparity", vmin=float(vmin), vmax=float(vmax), title=title,
              valid=valid, label="disparity (px)")
    _tight_maps(fig, right=0.88)
    return _finish(fig, path)


def error_map(pred, gt, valid=None, *, vmax: float = 5.0, title: str = "", path=None,
              size_px: tuple[int, int] | None = None):
    """Absolute error |pred - gt| on the shared scale [0, vmax] px (invalid GT grey)."""
    p, g = _map2d(pred, "pred"), _map2d(gt, "gt")
    if p.shape != g.shape:
        raise InputError(f"pred {p.shape} and gt {g.shape} sizes differ")
    with np.errstate(invalid="ignore"):
        e = np.abs(p - g)
    fig = _new_figure(size_px or _default_size(*e.shape))
    ax = fig.add_subplot(1, 1, 1)
    _show_map(fig, ax, e, kind="error", vmin=0.0, vmax=float(vmax), title=title, valid=valid,
              label="|error| (px)")
    _tight_maps(fig, right=0.88)
    return _finish(fig, path)


def sparsification_plot(curves: dict, oracle=None, path=None, *, ylabel: str = "EPE (px)",
                        title: str = "Sparsification", size_px: tuple[int, int] = (640, 480)):
    """Metric of the kept pixels versus density for several confidences (and the oracle).

    ``curves``: ``{label: (density, values)}`` (a :class:`cststereo.metrics.Curve` works);
    ``oracle``: ``(density, values)`` or None. Density is drawn in percent.
    """
    if not curves and oracle is None:
        raise InputError("sparsification_plot: no curve given")
    fig = _new_figure(size_px)
    ax = fig.add_subplot(1, 1, 1)
    for label, c in curves.items():
        ax.plot(100 * np.asarray(c[0]), np.asarray(c[1]), marker="o", markersize=3, label=str(label))
    if oracle is not None:
        ax.plot(100 * np.asarray(oracle[0]), np.asarray(oracle[1]), "k--", label="oracle")
    ax.set_xlabel("density (% of pixels kept)")
    ax.set_ylabel(ylabel)
    ax.set_xlim(0, 100)
    ax.grid(True, alpha=0.3)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _finish(fig, path)


def _shared_ranges(panels: Sequence[tuple]) -> dict[str, tuple[float, float]]:
    """One [vmin, vmax] per map kind over all its panels (errors from 0)."""
    ranges: dict[str, tuple[float, float]] = {"confidence": (0.0, 1.0), "mask": (0.0, 1.0)}
    for kind in ("disparity", "error"):
        vals = [a[np.isfinite(a)] for _, a, k in panels if k == kind]
        vals = [v for v in vals if v.size]
        if not vals:
            continue
        allv = np.concatenate(vals)
        lo = 0.0 if kind == "error" else float(allv.min())
        hi = float(np.percentile(allv, 99)) if kind == "error" else float(allv.max())
        ranges[kind] = (lo, hi if hi > lo else lo + 1.0)
    return ranges


def side_by_side(panels: Sequence[tuple], path=None, *, ncols: int | None = None,
                 size_px: tuple[int, int] | None = None):
    """A grid of panels ``(title, array, kind)``; maps of the same kind share one colour range.

    ``kind``: ``"image"`` (3,H,W or H,W,3 in 0..255), ``"disparity"`` (shared min..max),
    ``"error"`` (shared 0..99th percentile), ``"confidence"`` (0..1), ``"mask"`` (0/1).
    """
    if not panels:
        raise InputError("side_by_side: no panel given")
    prepared = []
    for i, panel in enumerate(panels):
        if len(panel) != 3:
            raise InputError(f"panel {i}: expected (title, array, kind), got {len(panel)} items")
        title, arr, kind = panel
        if kind not in PANEL_KINDS:
            raise InputError(f"panel {title!r}: unknown kind {kind!r}; choose from {list(PANEL_KINDS)}")
        a = _rgb(arr, title) if kind == "image" else _map2d(arr, title)
        prepared.append((str(title), a, kind))
    ncols = ncols or min(len(prepared), 3)
    nrows = math.ceil(len(prepared) / ncols)
    h, w = prepared[0][1].shape[:2]
    fig = _new_figure(size_px or _default_size(h, w, ncols, nrows))
    ranges = _shared_ranges(prepared)
    for i, (title, a, kind) in enumerate(prepared):
        ax = fig.add_subplot(nrows, ncols, i + 1)
        if kind == "image":
            ax.imshow(a, interpolation="nearest")
            ax.set_axis_off()
            ax.set_title(title, fontsize=10)
        else:
            lo, hi = ranges[kind]
            _show_map(fig, ax, a.astype(np.float64), kind=kind, vmin=lo, vmax=hi, title=title)
    _tight_maps(fig)
    return _finish(fig, path)


def fig_to_base64_png(fig) -> str:
    """PNG bytes of a matplotlib figure as a base64 ASCII string (for ``<img src="data:...">``)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    return base64.b64encode(buf.getvalue()).decode("ascii")


TRAINING_PANELS = (
    ("loss", ("loss",)),
    ("mean weight", ("mean_w_rc", "mean_w_ic", "mean_w_soft", "frac_w_soft_gt_0.5")),
    ("validation EPE (px)", ("val_student_epe", "val_teacher_epe", "val_epe", "val_ema_epe")),
)


def training_curves(rows: Sequence[dict], path=None, *, size_px: tuple[int, int] = (960, 320),
                    panels: Sequence[tuple[str, Sequence[str]]] = TRAINING_PANELS):
    """One panel per ``(ylabel, log keys)`` of ``panels`` against step, from log.jsonl rows
    (default: loss, mean pseudo-label weights and validation EPE)."""
    if not rows:
        raise InputError("training_curves: no log rows")
    fig = _new_figure(size_px)
    for i, (ylabel, keys) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), i + 1)
        for k in keys:
            pts = [(r["step"], r[k]) for r in rows if isinstance(r.get(k), (int, float))]
            if pts:
                xs, ys = zip(*pts)
                ax.plot(xs, ys, marker="o" if len(pts) < 30 else None, markersize=3, label=k)
        ax.set_xlabel("step")
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    fig.tight_layout()
    return _finish(fig, path)
