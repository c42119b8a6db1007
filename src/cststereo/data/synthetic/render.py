"""Rendering of a synthetic scene: the visibility rule of each view (:func:`visible_grid`,
:func:`visible_points`; see :mod:`cststereo.data.synthetic`), shading of the visible layers, the
box filter of the anti-aliasing sub-samples, the camera model (vignetting, gain, gamma, blur,
noise) and :func:`render_scene` / :func:`render_pair`, which give both views with exact
disparity, nocc and layer labels.
"""
from __future__ import annotations

import numpy as np

from cststereo.data.synthetic.presets import SynthPreset
from cststereo.data.synthetic.scene import Layer, Scene, sample_scene
from cststereo.data.synthetic.textures import texture_rgb
from cststereo.errors import InputError


NOCC_TOL = 1e-3  # px: "same x" tolerance of the nocc rule


# --------------------------------------------------------------------------------------------
# Visibility
# --------------------------------------------------------------------------------------------
def _layer_disp_bounds(layer: Layer) -> tuple[float, float]:
    x0, x1, y0, y1 = layer.bbox
    ds = [layer.disparity(x, y) for x in (x0, x1) for y in (y0, y1)]
    return min(ds), max(ds)


def visible_grid(scene: Scene, xs: np.ndarray, ys: np.ndarray, view: str):
    """Visible layer on the grid ``xs`` (columns, sorted) x ``ys`` (rows, sorted) of ``view``.

    Returns (label int16 h,w; left-frame x float64 h,w; disparity float64 h,w). For the right
    view ``xs`` are right-image coordinates u and the returned x solves x - d(x, y) = u.
    """
    return _visible_grid(scene, xs, ys, view)[:3]


def _visible_grid(scene: Scene, xs: np.ndarray, ys: np.ndarray, view: str):
    """:func:`visible_grid` plus each object's grid window {k: (r0, r1, c0, c1)}."""
    boxes = {}
    X = xs[None, :]
    Y = ys[:, None]
    shape = (len(ys), len(xs))
    bg = scene.layers[0]
    xl = np.broadcast_to(X, shape).copy() if view == "left" else \
        np.broadcast_to(bg.solve_right(X, Y), shape).copy()
    disp = bg.disparity(xl, Y)
    label = np.zeros(shape, np.int16)
    for k, layer in enumerate(scene.layers[1:], 1):
        x0, x1, y0, y1 = layer.bbox
        if view == "right":
            dlo, dhi = _layer_disp_bounds(layer)
            x0, x1 = x0 - dhi, x1 - dlo
        c0, c1 = np.searchsorted(xs, x0 - 1e-6), np.searchsorted(xs, x1 + 1e-6, "right")
        r0, r1 = np.searchsorted(ys, y0 - 1e-6), np.searchsorted(ys, y1 + 1e-6, "right")
        if c0 >= c1 or r0 >= r1:
            continue
        Xs, Ys = xs[None, c0:c1], ys[r0:r1, None]
        xk = np.broadcast_to(Xs if view == "left" else layer.solve_right(Xs, Ys), (r1 - r0, c1 - c0))
        dk = layer.disparity(xk, Ys)
        upd = layer.contains(xk, np.broadcast_to(Ys, xk.shape)) & (dk > disp[r0:r1, c0:c1])
        np.copyto(disp[r0:r1, c0:c1], dk, where=upd)
        np.copyto(xl[r0:r1, c0:c1], xk, where=upd)
        label[r0:r1, c0:c1][upd] = k
        boxes[k] = (r0, r1, c0, c1)
    return label, xl, disp, boxes


def visible_points(scene: Scene, u: np.ndarray, y: np.ndarray, view: str):
    """Visible layer at arbitrary points (u, y) (equal-shape arrays) of ``view``.

    Same rule and outputs as :func:`visible_grid` (label, left-frame x, disparity).
    """
    u = np.asarray(u, np.float64)
    y = np.broadcast_to(np.asarray(y, np.float64), u.shape)
    bg = scene.layers[0]
    xl = u.copy() if view == "left" else bg.solve_right(u, y)
    disp = bg.disparity(xl, y)
    label = np.zeros(u.shape, np.int16)
    for k, layer in enumerate(scene.layers[1:], 1):
        x0, x1, y0, y1 = layer.bbox
        if view == "right":
            dlo, dhi = _layer_disp_bounds(layer)
            x0, x1 = x0 - dhi, x1 - dlo
        idx = np.nonzero((u >= x0 - 1e-6) & (u <= x1 + 1e-6) & (y >= y0 - 1e-6) & (y <= y1 + 1e-6))
        if not idx[0].size:
            continue
        us, ys = u[idx], y[idx]
        xk = us if view == "left" else layer.solve_right(us, ys)
        dk = layer.disparity(xk, ys)
        upd = layer.contains(xk, ys) & (dk > disp[idx])
        sel = tuple(i[upd] for i in idx)
        disp[sel], xl[sel], label[sel] = dk[upd], xk[upd], k
    return label, xl, disp


# --------------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------------
def _shade_view(scene: Scene, label, xl, ys, boxes, view_index: int, light: bool) -> np.ndarray:
    """Colour (h, w, 3) float32 of the visible layers' textures at (xl, y) (with light gains)."""
    img = np.empty(label.shape + (3,), np.float32)
    Y = np.broadcast_to(ys[:, None], label.shape)
    for k, layer in enumerate(scene.layers):
        win = (slice(None), slice(None))
        if k:
            if k not in boxes:
                continue
            r0, r1, c0, c1 = boxes[k]
            win = (slice(r0, r1), slice(c0, c1))
        mask = label[win] == k
        if not mask.any():
            continue
        rgb = texture_rgb(layer.texture, xl[win][mask], Y[win][mask])
        if light and layer.gains[view_index] != 1.0:
            rgb *= np.float32(layer.gains[view_index])
        img[win][mask] = rgb
    return img


def _box_down(img: np.ndarray, s: int) -> np.ndarray:
    """Average s x s blocks of (h*s, w*s, 3)."""
    if s == 1:
        return img
    if s == 2:
        out = img[0::2, 0::2] + img[0::2, 1::2]
        out += img[1::2, 0::2]
        out += img[1::2, 1::2]
        return out * np.float32(0.25)
    h, w = img.shape[0] // s, img.shape[1] // s
    return img.reshape(h, s, w, s, 3).mean(axis=(1, 3))


def _gaussian_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Separable Gaussian blur of (h, w, 3) with reflected borders."""
    if sigma <= 0:
        return img
    rad = max(1, int(np.ceil(3 * sigma)))
    t = np.arange(-rad, rad + 1, dtype=np.float32)
    ker = np.exp(-0.5 * (t / sigma) ** 2)
    ker /= ker.sum()
    for axis in (0, 1):
        pad = [(0, 0)] * 3
        pad[axis] = (rad, rad)
        p = np.pad(img, pad, mode="reflect")
        n = img.shape[axis]
        acc = np.zeros_like(img)
        for i, w in enumerate(ker):
            acc += w * (p[i:i + n] if axis == 0 else p[:, i:i + n])
        img = acc
    return img


def _degrade(img: np.ndarray, photo: dict, view: int, rng: np.random.Generator) -> np.ndarray:
    """Camera model on (h, w, 3) 0..255: vignetting, gain, gamma, blur, noise."""
    h, w = img.shape[:2]
    v = photo["views"][view]
    if v["vignette"] > 0:
        cx, cy = v["vcenter"]
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / float(h * h + w * w)
        img = img * (1.0 - v["vignette"] * r2)[..., None]
    img = np.clip(img * v["gain"].astype(np.float32), 0, 255)
    if v["gamma"] != 1.0:
        img = 255.0 * (img / 255.0) ** np.float32(v["gamma"])
    img = _gaussian_blur(img.astype(np.float32), photo["blur"])
    if v["noise"] > 0:
        img = img + rng.standard_normal(img.shape, dtype=np.float32) * np.float32(v["noise"])
    return img


def render_scene(scene: Scene, degrade: bool = True, supersample: int = 2) -> dict[str, np.ndarray]:
    """Render both views and the exact labels of ``scene``.

    Returns left, right (uint8 H,W,3), disp, disp_right (float32 H,W, px), nocc, nocc_right
    (bool H,W), layer (int16 H,W: visible layer of each left pixel). ``degrade=False`` gives the
    clean pair: no camera model (vignetting, gain, gamma, blur, noise) and no view-dependent
    lighting, so the views differ by geometry only;
    ``supersample`` sub-samples per pixel and axis (2: anti-aliased; 1: point samples).
    """
    H, W = scene.height, scene.width
    s = int(supersample)
    offs = (np.arange(s) + 0.5) / s - 0.5
    xs2 = (np.arange(W)[:, None] + offs[None, :]).ravel()
    ys2 = (np.arange(H)[:, None] + offs[None, :]).ravel()
    rng = np.random.default_rng(scene.photometric.get("noise_seed", 0))
    images = []
    for vi, view in enumerate(("left", "right")):
        label, xl, _, boxes = _visible_grid(scene, xs2, ys2, view)
        img = _box_down(_shade_view(scene, label, xl, ys2, boxes, vi, degrade), s)
        if degrade:
            img = _degrade(img, scene.photometric, vi, rng)
        images.append(np.clip(np.rint(img), 0, 255).astype(np.uint8))
    xs, ys = np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64)
    lab_l, x_l, d_l = visible_grid(scene, xs, ys, "left")
    lab_r, x_r, d_r = visible_grid(scene, xs, ys, "right")
    Y = np.broadcast_to(ys[:, None], (H, W))
    u = x_l - d_l
    lab_u, x_u, _ = visible_points(scene, u, Y, "right")
    nocc = (lab_u == lab_l) & (np.abs(x_u - x_l) <= NOCC_TOL) & (u >= 0) & (u <= W - 1)
    xr = np.broadcast_to(xs[None, :], (H, W)) + d_r  # left point seen by each right pixel
    lab_x, _, _ = visible_points(scene, xr, Y, "left")
    nocc_r = (lab_x == lab_r) & (np.abs(xr - x_r) <= NOCC_TOL) & (xr >= 0) & (xr <= W - 1)
    return {"left": images[0], "right": images[1], "disp": d_l.astype(np.float32),
            "disp_right": d_r.astype(np.float32), "nocc": nocc, "nocc_right": nocc_r,
            "layer": lab_l}


def _as_rng(seed) -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    return np.random.default_rng(seed)


def render_pair(preset: str | SynthPreset, height: int, width: int, seed=0,
                degrade: bool = True) -> dict[str, np.ndarray]:
    """Draw and render one scene: see :func:`render_scene` for the returned arrays.

    ``seed``: int, ``numpy.random.SeedSequence`` or ``Generator``; the same seed gives the same
    pair. ``degrade=False`` gives the clean pair of the same scene (no camera model).
    """
    _check_size(height, width)
    scene = sample_scene(preset, height, width, _as_rng(seed))
    return render_scene(scene, degrade=degrade)


def _check_size(height: int, width: int) -> None:
    if int(height) != height or int(width) != width or height < 8 or width < 8:
        raise InputError(f"synthetic image size must be integers >= 8, got {height}x{width}")
