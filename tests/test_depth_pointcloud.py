"""Depth and point clouds from calibration (issue 13 item 2): exact geometry of planes, the
calibration formats, resizing, and PLY files read back by a parser written here from the PLY spec."""
import numpy as np
import pytest

from cststereo import io
from cststereo.cli import main
from cststereo.errors import FileFormatError, InputError
from cststereo.geometry import (StereoCalib, depth_from_disparity, point_cloud, read_calib, write_depth_png,
                                write_ply)

H, W = 48, 80
FX, FY, CX, CY, B, DOFFS = 120.0, 118.0, 41.3, 22.7, 0.16, 3.5  # px, px, px, px, m, px


def _calib_txt(path, fx=FX, cx=CX, cy=CY, doffs=DOFFS, baseline_mm=B * 1000, width=W, height=H, fy=FY):
    path.write_text(f"cam0=[{fx} 0 {cx}; 0 {fy} {cy}; 0 0 1]\ncam1=[{fx} 0 {cx + doffs}; 0 {fy} {cy}; 0 0 1]\n"
                    f"doffs={doffs}\nbaseline={baseline_mm}\nwidth={width}\nheight={height}\nndisp=64\n"
                    "isint=0\nvmin=2\nvmax=60\ndyavg=0\ndymax=0\n")
    return path


def _plane_disparity(normal, c, calib, h=H, w=W):
    """The disparity a rectified pair sees of the plane n . P = c (independently of the code under
    test: each pixel's ray r = ((x - cx) / fx, (y - cy) / fy, 1) meets it at Z = c / (n . r))."""
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    n = np.asarray(normal, np.float64) / np.linalg.norm(normal)
    z = c / (n[0] * (xs - calib.cx) / calib.fx + n[1] * (ys - calib.cy) / calib.fy + n[2])
    return calib.fx * calib.baseline / z - calib.doffs, z


def _fit_plane(pts):
    """Unit normal (sign: z >= 0) and offset of the least-squares plane through N,3 points."""
    pts = np.asarray(pts, np.float64)
    centre = pts.mean(axis=0)
    n = np.linalg.svd(pts - centre, full_matrices=False)[2][-1]
    n = n if n[2] >= 0 else -n
    return n, float(n @ centre)


def _read_ply(path):
    """An independent binary PLY parser (header per the PLY spec, body with numpy)."""
    raw = path.read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    lines = raw[:end].decode("ascii").splitlines()
    assert lines[0] == "ply"
    fmt = lines[1].split()
    assert fmt[:2] == ["format", "binary_little_endian"] and fmt[2] == "1.0"
    types = {"float": "<f4", "double": "<f8", "uchar": "u1", "char": "i1", "ushort": "<u2", "short": "<i2",
             "uint": "<u4", "int": "<i4"}
    count, props = None, []
    for line in lines[2:]:
        words = line.split()
        if words[0] == "element":
            assert words[1] == "vertex" and count is None
            count = int(words[2])
        elif words[0] == "property":
            props.append((words[2], types[words[1]]))
    data = np.frombuffer(raw[end:], dtype=np.dtype(props), count=count)
    assert len(raw) == end + count * np.dtype(props).itemsize  # nothing after the vertices
    return data, [p for p, _ in props], [ln for ln in lines if ln.startswith("comment")]


def test_fronto_parallel_plane_gives_points_on_that_plane(tmp_path):
    cal = StereoCalib(FX, FY, CX, CY, B, DOFFS, W, H)
    disp, z_true = _plane_disparity((0, 0, 1), 2.5, cal)
    assert np.allclose(z_true, 2.5)
    depth, known = depth_from_disparity(disp.astype(np.float32), cal)
    assert known.all()
    np.testing.assert_allclose(depth, 2.5, rtol=1e-5)
    pts, idx = point_cloud(depth, cal, known)
    assert pts.shape == (H * W, 3)
    np.testing.assert_allclose(pts[:, 2], 2.5, rtol=1e-5)
    ys, xs = np.divmod(idx, W)
    np.testing.assert_allclose(pts[:, 0], (xs - CX) * 2.5 / FX, atol=1e-5)
    np.testing.assert_allclose(pts[:, 1], (ys - CY) * 2.5 / FY, atol=1e-5)
    # the 16-bit PNG holds millimetres
    assert write_depth_png(tmp_path / "d.png", depth, known) == 0
    mm, valid = io.read_disparity(tmp_path / "d.png", scale=1.0)
    assert valid.all() and (mm == 2500).all()
    # beyond 65.535 m a uint16 mm PNG cannot hold the depth: 0 (unknown) there, counted
    far = depth.copy()
    far[:2] = 70.0
    assert write_depth_png(tmp_path / "far.png", far, known) == 2 * W
    mm, valid = io.read_disparity(tmp_path / "far.png", scale=1.0)
    assert not valid[:2].any() and (mm[2:] == 2500).all()


def test_slanted_plane_gives_its_normal_and_unknown_pixels_are_left_out():
    cal = StereoCalib(FX, FY, CX, CY, B, DOFFS, W, H)
    normal = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
    disp, _ = _plane_disparity(normal, 1.8, cal)
    disp[:5, :7] = 0.0  # no match
    disp[10, 10] = -2.0  # a network error
    conf = np.ones((H, W), np.float32)
    conf[20:24, 30:40] = 0.2
    depth, known = depth_from_disparity(disp.astype(np.float32), cal, conf, min_confidence=0.5)
    assert not known[:5, :7].any() and not known[10, 10] and not known[20:24, 30:40].any()
    assert known.sum() == H * W - 35 - 1 - 40
    assert np.isinf(depth[~known]).all() and np.isfinite(depth[known]).all()
    pts, _ = point_cloud(depth, cal, known)
    n, c = _fit_plane(pts)
    assert np.degrees(np.arccos(min(1.0, float(n @ normal)))) < 0.01
    assert c == pytest.approx(1.8, rel=1e-4)
    with pytest.raises(InputError, match="confidence"):
        depth_from_disparity(disp, cal, None, min_confidence=0.5)


def test_calibration_formats(tmp_path):
    mb = read_calib(_calib_txt(tmp_path / "calib.txt"))
    assert (mb.fx, mb.fy, mb.cx, mb.cy, mb.doffs, mb.width, mb.height) == (FX, FY, CX, CY, DOFFS, W, H)
    assert mb.baseline == pytest.approx(B)  # mm -> m
    # KITTI 2015 calib_cam_to_cam.txt (values of its frame 000000; other rows abridged)
    p2 = "7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 " \
         "0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03"
    p3 = "7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 " \
         "2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03"
    (tmp_path / "cam_to_cam.txt").write_text(
        "calib_time: 09-Jan-2012 13:57:47\ncorner_dist: 9.950000e-02\nS_02: 1.392000e+03 5.120000e+02\n"
        f"S_rect_02: 1.242000e+03 3.750000e+02\nP_rect_02: {p2}\nS_rect_03: 1.242000e+03 3.750000e+02\n"
        f"P_rect_03: {p3}\n")
    k15 = read_calib(tmp_path / "cam_to_cam.txt")
    assert k15.baseline == pytest.approx((44.85728 + 339.5242) / 721.5377)
    assert k15.baseline == pytest.approx(0.5327, abs=1e-4)
    assert (k15.fx, k15.cx, k15.cy, k15.doffs, k15.width, k15.height) == (721.5377, 609.5593, 172.854, 0.0, 1242, 375)
    # KITTI 2012 / object calib: P0..P3 lines, no size
    (tmp_path / "000000.txt").write_text(f"P0: {p2}\nP1: {p3}\nP2: {p2}\nP3: {p3}\nTr: {p2}\n")
    k12 = read_calib(tmp_path / "000000.txt")
    assert k12.baseline == pytest.approx(k15.baseline) and k12.width is None
    # errors name the file and the formats
    (tmp_path / "junk.txt").write_text("hello=1\n")
    with pytest.raises(FileFormatError, match="junk.txt.*Middlebury"):
        read_calib(tmp_path / "junk.txt")
    (tmp_path / "swapped.txt").write_text(f"P2: {p3}\nP3: {p2}\n")
    with pytest.raises(FileFormatError, match="baseline"):
        read_calib(tmp_path / "swapped.txt")
    with pytest.raises(InputError, match="aspect ratio"):
        mb.for_image(W, H // 2)


def test_a_calibration_for_another_size_gives_the_same_plane():
    """Image and disparity resized together (fx, cx, doffs scale, d scales): same depth, same plane."""
    full = StereoCalib(2 * FX, 2 * FY, 2 * CX + 0.5, 2 * CY + 0.5, B, 2 * DOFFS, 2 * W, 2 * H)
    half, resized = full.for_image(W, H)
    assert resized
    assert (half.fx, half.fy, half.cx, half.cy, half.doffs) == pytest.approx((FX, FY, CX, CY, DOFFS))
    normal = np.array([-0.25, 0.1, 1.0]) / np.linalg.norm([-0.25, 0.1, 1.0])
    planes = []
    for cal, h, w in ((full, 2 * H, 2 * W), (half, H, W)):
        disp, z = _plane_disparity(normal, 3.0, cal, h, w)
        depth, known = depth_from_disparity(disp.astype(np.float32), cal)
        np.testing.assert_allclose(depth, z, rtol=1e-5)
        planes.append(_fit_plane(point_cloud(depth, cal, known)[0]))
    for n, c in planes:
        assert float(n @ normal) > np.cos(np.radians(0.01)) and c == pytest.approx(3.0, rel=1e-4)


def test_ply_writer_round_trip_and_errors(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, size=(50, 3)).astype(np.uint8)
    conf = rng.random(50).astype(np.float32)
    write_ply(tmp_path / "c.ply", pts, rgb, {"confidence": conf}, comments=("hello",))
    data, names, comments = _read_ply(tmp_path / "c.ply")
    assert names == ["x", "y", "z", "red", "green", "blue", "confidence"] and comments == ["comment hello"]
    np.testing.assert_array_equal(np.stack([data["x"], data["y"], data["z"]], 1), pts)
    np.testing.assert_array_equal(np.stack([data["red"], data["green"], data["blue"]], 1), rgb)
    np.testing.assert_array_equal(data["confidence"], conf)
    write_ply(tmp_path / "empty.ply", np.zeros((0, 3), np.float32))
    assert len(_read_ply(tmp_path / "empty.ply")[0]) == 0
    with pytest.raises(InputError, match="N,3"):
        write_ply(tmp_path / "bad.ply", pts[:, :2])
    with pytest.raises(InputError, match="property"):
        write_ply(tmp_path / "bad.ply", pts, properties={"bad name": conf})


def test_ply_bytes_equal_plyfiles(tmp_path):
    """fixtures/plyfile_5_points.ply was written by plyfile 1.1.5 (outside the repo, from these
    arrays, binary little-endian): our writer produces the same bytes."""
    from pathlib import Path

    pts = np.arange(15, dtype=np.float32).reshape(5, 3) * 0.5 - 1.0
    rgb = (np.arange(15).reshape(5, 3) * 17 % 256).astype(np.uint8)
    conf = np.linspace(0, 1, 5, dtype=np.float32)
    ref = Path(__file__).parent / "fixtures" / "plyfile_5_points.ply"
    write_ply(tmp_path / "ours.ply", pts, rgb, {"confidence": conf}, comments=("written by plyfile 1.1.5",))
    assert (tmp_path / "ours.ply").read_bytes() == ref.read_bytes()


# ----------------------------------------------------------------------------------------------
# the command line


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    from cststereo.data.synthetic import write_dataset

    root = tmp_path_factory.mktemp("depth")
    write_dataset(root / "pairs", "source", n=1, size=(H, W), seed=5, progress=False)
    _calib_txt(root / "calib.txt")
    _calib_txt(root / "calib_full.txt", fx=2 * FX, fy=2 * FY, cx=2 * CX + 0.5, cy=2 * CY + 0.5, doffs=2 * DOFFS,
               width=2 * W, height=2 * H)
    return root


def _predict(root, out, *extra):
    return main(["predict", "-c", "raft_stereo_tiny-synth", "--left", str(root / "pairs" / "left" / "000000.png"),
                 "--right", str(root / "pairs" / "right" / "000000.png"), "--out", str(out), "--iters", "3",
                 "--no-progress", "--threads", "1", *extra])


def test_predict_calib_writes_a_slanted_plane_as_depth_png_and_ply(pair, monkeypatch, capsys):
    """predict's disparity replaced by a slanted plane's: depth.pfm, the mm PNG and the PLY hold it
    exactly; the PLY's colours are the left image's and its confidence the w_soft map."""
    import torch

    import cststereo.engine.evaluate as ev
    from cststereo.types import StereoOutput

    cal = read_calib(pair / "calib.txt")
    normal = np.array([0.2, 0.3, 1.0]) / np.linalg.norm([0.2, 0.3, 1.0])
    plane, z_true = _plane_disparity(normal, 2.0, cal)
    real_predict = ev.predict

    def plane_predict(model, left, right, **kw):
        out = real_predict(model, left, right, **kw)
        d = torch.from_numpy(plane.astype(np.float32))[None, None]
        return StereoOutput(disp=d, disp_iters=[d], aux=out.aux)

    monkeypatch.setattr(ev, "predict", plane_predict)
    out = pair / "plane"
    assert _predict(pair, out, "--calib", str(pair / "calib.txt"), "--ply", "--confidence") == 0
    assert "100.0 % known" in capsys.readouterr().out
    depth = io.read_pfm(out / "000000_depth.pfm")
    np.testing.assert_allclose(depth, z_true, rtol=1e-5)
    mm, _ = io.read_disparity(out / "000000_depth_mm.png", scale=1.0)
    np.testing.assert_array_equal(mm, np.round(z_true * 1000))
    data, names, comments = _read_ply(out / "000000.ply")
    assert names == ["x", "y", "z", "red", "green", "blue", "confidence"] and len(data) == H * W
    assert any("metres" in c for c in comments)
    pts = np.stack([data["x"], data["y"], data["z"]], 1)
    n, c = _fit_plane(pts)
    assert float(n @ normal) > np.cos(np.radians(0.01)) and c == pytest.approx(2.0, rel=1e-4)
    left = io.read_image(pair / "pairs" / "left" / "000000.png").reshape(-1, 3)
    np.testing.assert_array_equal(np.stack([data["red"], data["green"], data["blue"]], 1), left)
    np.testing.assert_allclose(data["confidence"], io.read_pfm(out / "000000_w_soft.pfm").reshape(-1), atol=1e-6)


def test_predict_min_confidence_scale_and_a_calibration_for_the_full_size(pair, capsys):
    # --min-confidence: pixels below it are unknown (+inf, 0 mm, not in the PLY)
    out = pair / "conf"
    assert _predict(pair, out, "--calib", str(pair / "calib.txt"), "--ply", "--confidence",
                    "--min-confidence", "0.5") == 0
    w_soft = io.read_pfm(out / "000000_w_soft.pfm")
    disp = io.read_pfm(out / "000000.pfm")
    known = (w_soft >= 0.5) & (disp > 0)
    assert 0 < known.sum() < H * W  # the threshold removes some pixels, not all
    depth = io.read_pfm(out / "000000_depth.pfm")
    assert np.isinf(depth[~known]).all()
    np.testing.assert_allclose(depth[known], FX * B / (disp[known] + DOFFS), rtol=1e-5)
    assert len(_read_ply(out / "000000.ply")[0]) == known.sum()
    # --scale 0.75: the disparity comes back in input pixels, so the input's calibration applies
    # as it is; a calib.txt for twice the size is rescaled (with a note) and gives the same depth
    capsys.readouterr()
    for name, calib in (("half", "calib.txt"), ("half_full_calib", "calib_full.txt")):
        assert _predict(pair, pair / name, "--calib", str(pair / calib), "--scale", "0.75") == 0
        d = io.read_pfm(pair / name / "000000.pfm")
        z = io.read_pfm(pair / name / "000000_depth.pfm")
        ok = d > 0
        np.testing.assert_allclose(z[ok], FX * B / (d[ok] + DOFFS), rtol=1e-4)
    assert "is for another image size; scaled to 48x80 (HxW)" in capsys.readouterr().out
    # --focal/--baseline/--doffs instead of a file
    assert _predict(pair, pair / "focal", "--focal", str(FX), "--baseline", str(B), "--doffs", str(DOFFS)) == 0
    d = io.read_pfm(pair / "focal" / "000000.pfm")
    np.testing.assert_allclose(io.read_pfm(pair / "focal" / "000000_depth.pfm"), FX * B / (d + DOFFS), rtol=1e-5)


def test_predict_calib_folder_finds_each_kitti_frames_file(pair, tmp_path):
    """--calib DIR: 000000_10.png uses DIR/000000.txt (KITTI's per-frame calibration files)."""
    left, right = tmp_path / "image_2", tmp_path / "image_3"
    for side, d in (("left", left), ("right", right)):
        d.mkdir()
        (d / "000000_10.png").write_bytes((pair / "pairs" / side / "000000.png").read_bytes())
    calib = tmp_path / "calib"
    calib.mkdir()
    p2 = f"{FX} 0 {CX} 0 0 {FY} {CY} 0 0 0 1 0"
    p3 = f"{FX} 0 {CX + DOFFS} {-FX * B} 0 {FY} {CY} 0 0 0 1 0"
    (calib / "000000.txt").write_text(f"P0: {p2}\nP1: {p3}\nP2: {p2}\nP3: {p3}\n")
    assert main(["predict", "-c", "raft_stereo_tiny-synth", "--left", str(left), "--right", str(right),
                 "--out", str(tmp_path / "out"), "--iters", "3", "--no-progress", "--threads", "1",
                 "--calib", str(calib)]) == 0
    d = io.read_pfm(tmp_path / "out" / "000000_10.pfm")
    z = io.read_pfm(tmp_path / "out" / "000000_10_depth.pfm")
    ok = d > 0
    np.testing.assert_allclose(z[ok], FX * B / (d[ok] + DOFFS), rtol=1e-5)


@pytest.mark.parametrize("extra, message", [
    (["--ply"], "--ply needs a calibration"),
    (["--focal", "100"], "go together"),
    (["--calib", "calib.txt", "--focal", "1", "--baseline", "1"], "not both"),
    (["--calib", "calib.txt", "--doffs", "3"], "not both"),
    (["--doffs", "3"], "go together"),
    (["--focal", "100", "--baseline", "-1"], "must be > 0"),
    (["--calib", "calib.txt", "--min-confidence", "2"], "0..1"),
    (["--calib", "nope.txt"], "nope.txt: not found"),
])
def test_predict_depth_option_errors(pair, capsys, extra, message):
    extra = [str(pair / e) if e.endswith(".txt") else e for e in extra]
    assert _predict(pair, pair / "err", *extra) == 1
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
