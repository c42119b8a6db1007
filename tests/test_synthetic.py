"""Synthetic stereo generator: exact geometry, visibility, determinism, files and CLI."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from PIL import Image

from cststereo.cli import main as cli_main
from cststereo.data import synthetic as S
from cststereo.data.registry import build_dataset
from cststereo.errors import ConfigError, InputError


def sample_right(right: np.ndarray, u: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Linear interpolation of right (H, W, 3) at real columns u (H, W), rows y."""
    W = right.shape[1]
    x0 = np.floor(u).astype(int)
    f = (u - x0)[..., None]
    return right[y, np.clip(x0, 0, W - 1)] * (1 - f) + right[y, np.clip(x0 + 1, 0, W - 1)] * f


def warp_errors(left, right, disp, nocc, shift=3.0):
    """Mean |left(x) - right(x - d)| on nocc pixels, and the same at x - d - shift."""
    L, R = left.astype(np.float64), right.astype(np.float64)
    H, W = disp.shape
    yy, xx = np.mgrid[0:H, 0:W]
    e0 = np.abs(L - sample_right(R, xx - disp, yy)).mean(-1)
    ok = nocc & (xx - disp - shift >= 0)
    e3 = np.abs(L - sample_right(R, xx - disp - shift, yy)).mean(-1)
    return e0[nocc].mean(), e3[ok].mean()


@pytest.mark.parametrize("preset", ["source", "source_wide", "target_weak", "target_blur", "target_slant",
                                    "target_real"])
def test_warp_small_at_gt_disparity_clean(preset):
    for seed in (0, 1):
        out = S.render_pair(preset, 48, 96, seed, degrade=False)
        assert out["nocc"].mean() > 0.5
        e0, e3 = warp_errors(out["left"], out["right"], out["disp"], out["nocc"])
        assert e0 < 4.0, (preset, seed, e0)
        assert e0 * 3 < e3, (preset, seed, e0, e3)


def test_warp_source_and_degraded_target():
    out = S.render_pair("source", 48, 96, 3)
    e0, e3 = warp_errors(out["left"], out["right"], out["disp"], out["nocc"])
    assert e0 * 5 < e3
    noisy = S.render_pair("target_weak", 48, 96, 3)
    clean = S.render_pair("target_weak", 48, 96, 3, degrade=False)
    np.testing.assert_array_equal(noisy["disp"], clean["disp"])  # the camera model is photometric
    assert not np.array_equal(noisy["left"], clean["left"])
    e0n, e3n = warp_errors(noisy["left"], noisy["right"], noisy["disp"], noisy["nocc"])
    assert e0n < e3n


def _single_layer_scene(a, b, c, height=24, width=64, seed=0):
    scene = S.sample_scene("source", height, width, np.random.default_rng(seed))
    bg = dataclasses.replace(scene.layers[0], a=a, b=b, c=c)
    return dataclasses.replace(scene, layers=(bg,))


def test_fronto_parallel_layer_is_an_exact_shift():
    d = 5.0
    out = S.render_scene(_single_layer_scene(d, 0.0, 0.0), degrade=False)
    W = out["disp"].shape[1]
    np.testing.assert_array_equal(out["disp"], np.full_like(out["disp"], d))
    np.testing.assert_array_equal(out["disp_right"], np.full_like(out["disp"], d))
    # right pixel u sees exactly the left-frame samples of left pixel u + d
    np.testing.assert_array_equal(out["right"][:, : W - 5], out["left"][:, 5:])
    assert out["left"].std() > 10  # textured, so the equality is not trivial
    assert not np.array_equal(out["right"][:, : W - 6], out["left"][:, 6:])
    expected_nocc = np.broadcast_to(np.arange(W) >= d, out["nocc"].shape)
    np.testing.assert_array_equal(out["nocc"], expected_nocc)
    np.testing.assert_array_equal(out["nocc_right"], np.broadcast_to(np.arange(W) + d <= W - 1,
                                                                     out["nocc"].shape))


def test_slanted_layer_correspondence_analytic():
    a, b = 2.0, 0.2
    scene = _single_layer_scene(a, b, 0.0)
    out = S.render_scene(scene, degrade=False, supersample=1)  # point samples at pixel centres
    H, W = out["disp"].shape
    xs = np.arange(W)
    np.testing.assert_allclose(out["disp"], np.broadcast_to(a + b * xs, (H, W)), rtol=0, atol=1e-5)
    # x - d(x) = u  <=>  x = (u + a) / (1 - b) = 1.25 u + 2.5: u = 2 mod 4 lands on integer x
    us = np.arange(2, W, 4)
    xm = (1.25 * us + 2.5).astype(int)
    keep = xm < W
    us, xm = us[keep], xm[keep]
    assert len(us) >= 8
    diff = np.abs(out["right"][:, us].astype(int) - out["left"][:, xm].astype(int))
    assert diff.max() <= 1
    np.testing.assert_allclose(out["disp_right"], np.broadcast_to(2.5 + 0.25 * xs, (H, W)),
                               rtol=0, atol=1e-5)
    # with a vertical slant the right view still samples the texture where the solve says
    a, b, c = 3.0, -0.15, 0.1
    scene = _single_layer_scene(a, b, c)
    out = S.render_scene(scene, degrade=False, supersample=1)
    yy, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    x = (uu + a + c * yy) / (1 - b)
    assert np.allclose(x - (a + b * x + c * yy), uu)
    want = S.texture_rgb(scene.layers[0].texture, x.ravel(), yy.ravel()).reshape(H, W, 3)
    want = np.clip(np.rint(want), 0, 255)
    assert np.abs(out["right"].astype(int) - want).max() <= 1
    np.testing.assert_allclose(out["disp_right"], a + b * x + c * yy, rtol=0, atol=1e-4)


def _bisect_right_solve(layer, u, y):
    """Solve x - d(x, y) = u by bisection (independent of the closed form)."""
    lo = np.full(u.shape, -1e4)
    hi = np.full(u.shape, 1e4)
    for _ in range(80):
        mid = (lo + hi) / 2
        f = mid - layer.disparity(mid, y) - u
        lo = np.where(f < 0, mid, lo)
        hi = np.where(f < 0, hi, mid)
    return (lo + hi) / 2


def _brute_visible(scene, u, y, view):
    """Brute force: every layer, solve by bisection, keep the largest supported disparity."""
    best_d = np.full(u.shape, -np.inf)
    best_l = np.full(u.shape, -1)
    for k, layer in enumerate(scene.layers):
        x = u if view == "left" else _bisect_right_solve(layer, u, y)
        d = layer.disparity(x, y)
        better = layer.contains(x, y) & (d > best_d)
        best_d = np.where(better, d, best_d)
        best_l = np.where(better, k, best_l)
    return best_l, best_d


@pytest.mark.parametrize("preset,seed", [("source", 4), ("target_slant", 5), ("target_blur", 6),
                                         ("source_wide", 7)])
def test_visibility_and_nocc_match_brute_force(preset, seed):
    H, W = 14, 40
    scene = S.sample_scene(preset, H, W, np.random.default_rng(seed))
    out = S.render_scene(scene, degrade=False)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    lab_l, d_l = _brute_visible(scene, xx, yy, "left")
    np.testing.assert_array_equal(out["layer"], lab_l)
    np.testing.assert_allclose(out["disp"], d_l, rtol=0, atol=1e-4)
    u = xx - d_l
    lab_r, _ = _brute_visible(scene, u, yy, "right")
    nocc = (lab_r == lab_l) & (u >= 0) & (u <= W - 1)
    np.testing.assert_array_equal(out["nocc"], nocc)
    assert 0.05 < 1 - nocc.mean() < 0.9  # some occlusion, so the comparison means something
    lab_rr, d_r = _brute_visible(scene, xx, yy, "right")
    np.testing.assert_allclose(out["disp_right"], d_r, rtol=0, atol=1e-4)
    lab_back, _ = _brute_visible(scene, xx + d_r, yy, "left")
    nocc_r = (lab_back == lab_rr) & (xx + d_r <= W - 1)
    np.testing.assert_array_equal(out["nocc_right"], nocc_r)


def test_flip_gives_right_view_disparity():
    out = S.render_pair("source", 48, 96, 7, degrade=False)
    left, right = out["right"][:, ::-1], out["left"][:, ::-1]  # mirror both views and swap
    disp, nocc = out["disp_right"][:, ::-1], out["nocc_right"][:, ::-1]
    assert nocc.mean() > 0.5
    e0, e3 = warp_errors(left, right, disp, nocc)
    assert e0 * 5 < e3
    # the unflipped pair does not fit the right-view disparity
    e_wrong, _ = warp_errors(out["left"], out["right"], out["disp_right"], out["nocc"])
    assert e_wrong > e0


def test_render_is_deterministic_per_seed():
    a = S.render_pair("target_weak", 32, 64, 11)
    b = S.render_pair("target_weak", 32, 64, 11)
    c = S.render_pair("target_weak", 32, 64, 12)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert not np.array_equal(a["left"], c["left"])


def test_disparity_within_preset_range_scaled_with_width():
    preset = S.get_preset("source")
    for width in (64, 256):
        lo, hi = preset.disp_range_at(width)
        dmax = []
        for seed in range(3):
            d = S.render_pair(preset, 32, width, seed)["disp"]
            assert d.min() >= lo - 1e-4 and d.max() <= hi + 1e-4
            dmax.append(d.max())
        assert max(dmax) > lo + 0.5 * (hi - lo)
    assert preset.disp_range_at(256) == preset.disp_range
    assert preset.disp_range_at(1024)[1] == pytest.approx(2 * preset.disp_range[1])


def test_dataset_samples_are_index_independent():
    ds = S.SyntheticStereo("source", n=10, size=(24, 48), seed=3)
    s7 = ds[7]
    assert s7.name == "synthetic_source_000007" and s7.dataset == "synthetic"
    assert s7.left.shape == (3, 24, 48) and s7.left.dtype == torch.float32
    assert s7.disp.shape == (1, 24, 48) and s7.valid.all() and s7.nocc.dtype == torch.bool
    assert s7.meta["disp_right"].shape == (1, 24, 48)
    other = S.SyntheticStereo("source", n=50, size=(24, 48), seed=3)
    _ = other[3]
    for x, y in ((s7.left, other[7].left), (s7.disp, other[7].disp), (s7.nocc, other[7].nocc)):
        assert torch.equal(x, y)
    assert torch.equal(ds[-3].left, s7.left)
    assert not torch.equal(ds[6].left, s7.left)
    assert not torch.equal(S.SyntheticStereo("source", n=10, size=(24, 48), seed=4)[7].left, s7.left)
    # different presets with the same seed do not share a scene
    assert not torch.equal(S.SyntheticStereo("target_slant", n=10, size=(24, 48), seed=3)[7].disp,
                           s7.disp)
    unl = S.SyntheticStereo("source", n=10, size=(24, 48), seed=3, labels=False)[7]
    assert unl.disp is None and unl.nocc is None and torch.equal(unl.left, s7.left)
    with pytest.raises(IndexError):
        ds[10]


def test_registry_and_preset_errors():
    ds = build_dataset("synthetic", preset="target_blur", n=2, size=(16, 32))
    assert len(ds) == 2 and ds[1].name == "synthetic_target_blur_000001"
    with pytest.raises(ConfigError, match="known presets: source"):
        S.get_preset("nope")
    with pytest.raises(ConfigError, match="disp_range"):
        S.SynthPreset(name="bad", disp_range=(10.0, 1.0))
    with pytest.raises(ConfigError, match="texture_weights"):
        S.SynthPreset(name="bad", texture_weights=(("marble", 1.0),))
    with pytest.raises(InputError, match="3x64"):
        S.render_pair("source", 3, 64, 0)
    assert set(S.PRESETS) >= {"source", "target_weak", "target_blur"}
    assert S.PRESETS["target_blur"].disp_range[1] > S.PRESETS["source"].disp_range[1]


def _read_pfm(path):
    """Independent minimal PFM reader (handles endianness and bottom-to-top rows)."""
    with open(path, "rb") as f:
        assert f.readline().strip() == b"Pf"
        w, h = map(int, f.readline().split())
        scale = float(f.readline())
        data = np.frombuffer(f.read(), dtype="<f4" if scale < 0 else ">f4")
    return data.reshape(h, w)[::-1]


def test_write_dataset_round_trip(tmp_path):
    out = S.write_dataset(tmp_path / "ds", preset="target_real", n=3, size=(20, 40), seed=5,
                          progress=False, right_disp=True)
    ds = S.SyntheticStereo("target_real", n=3, size=(20, 40), seed=5)
    for i in range(3):
        s = ds[i]
        left = np.asarray(Image.open(out / "left" / f"{i:06d}.png"))
        right = np.asarray(Image.open(out / "right" / f"{i:06d}.png"))
        nocc = np.asarray(Image.open(out / "nocc" / f"{i:06d}.png"))
        np.testing.assert_array_equal(left, s.left.permute(1, 2, 0).numpy().astype(np.uint8))
        np.testing.assert_array_equal(right, s.right.permute(1, 2, 0).numpy().astype(np.uint8))
        assert set(np.unique(nocc)) <= {0, 255}
        np.testing.assert_array_equal(nocc == 255, s.nocc[0].numpy())
        np.testing.assert_array_equal(_read_pfm(out / "disp" / f"{i:06d}.pfm"), s.disp[0].numpy())
        np.testing.assert_array_equal(_read_pfm(out / "disp_right" / f"{i:06d}.pfm"),
                                      s.meta["disp_right"][0].numpy())
    folder = build_dataset("folder", root=out)  # the generic reader sees the same pairs
    assert len(folder) == 3
    for i in range(3):
        f, s = folder[i], ds[i]
        for k in ("left", "right", "disp", "nocc"):
            assert torch.equal(getattr(f, k), getattr(s, k)), k
    info = json.loads((out / "synth.json").read_text())
    assert info["n"] == 3 and info["size"] == [20, 40] and info["preset"]["name"] == "target_real"


def test_cli_synth(tmp_path, capsys):
    out = tmp_path / "cli"
    assert cli_main(["synth", "--out", str(out), "--n", "2", "--size", "16x32", "--seed", "1",
                     "--no-progress"]) == 0
    assert sorted(p.name for p in (out / "left").iterdir()) == ["000000.png", "000001.png"]
    assert np.asarray(Image.open(out / "left" / "000001.png")).shape == (16, 32, 3)
    assert cli_main(["synth", "--out", str(out), "--n", "2", "--size", "16x32"]) == 1
    assert "--overwrite" in capsys.readouterr().err
    assert cli_main(["synth", "--out", str(tmp_path / "x"), "--size", "16by32"]) == 1
    assert "HEIGHTxWIDTH" in capsys.readouterr().err
    assert cli_main(["synth", "--out", str(tmp_path / "x"), "--preset", "foo"]) == 1
    assert "known presets" in capsys.readouterr().err


def test_source_wide_covers_real_disparity_ranges_and_thin_structures():
    p = S.PRESETS["source_wide"]
    # up to a third of the width, at every width (the range scales with the image)
    for width in (192, 256, 448):
        lo, hi = p.disp_range_at(width)
        assert abs(hi / width - 85 / 256) < 1e-9 and lo < 0.01 * width
    rng = np.random.default_rng(0)
    maxima, thin, kinds = [], 0, set()
    for _ in range(30):
        scene = S.sample_scene(p, 128, 256, rng)
        for layer in scene.layers[1:]:
            kinds.add(layer.texture[0])
            x0, x1, y0, y1 = layer.bbox
            if layer.shape[0] == "polygon" and len(layer.shape[1]["vx"]) == 4:
                # a bar: its area (shoelace) over its longest side is its width in px
                vx, vy = layer.shape[1]["vx"], layer.shape[1]["vy"]
                area = 0.5 * abs(np.dot(vx, np.roll(vy, 1)) - np.dot(vy, np.roll(vx, 1)))
                side = max(np.hypot(vx[k] - vx[k - 1], vy[k] - vy[k - 1]) for k in range(4))
                thin += area / side <= 6.0
        maxima.append(S.render_scene(scene, degrade=False)["disp"].max())
    assert max(maxima) > 0.28 * 256 and np.median(maxima) > 0.15 * 256
    assert thin >= 5
    assert {"flat", "photo", "ramp", "stripes"} <= kinds
    # objects are drawn near the layer below more often than far in front (near_power = 2)
    assert p.near_power == 2.0 and S.PRESETS["source"].near_power == 1.0
