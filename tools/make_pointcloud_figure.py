"""The README's point cloud picture: the Motorcycle pair (scikit-image) through ``cststereo predict
--calib --ply``, drawn as a matplotlib 3-D scatter beside the cloud of its ground truth.

    python tools/make_pointcloud_figure.py [--scale 1] [--out docs/pointcloud_motorcycle.png]

Writes the pair and its calib.txt (the skimage copy's calibration, as the ``motorcycle`` dataset
holds it) into a scratch folder, runs the CLI exactly as a user would, reads the PLY back and
prints the depth error against the ground truth's depth on the pixels both know.
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _read_ply(path: Path) -> np.ndarray:
    raw = path.read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    header = raw[:end].decode("ascii").splitlines()
    types = {"float": "<f4", "uchar": "u1"}
    props = [(w[2], types[w[1]]) for w in (ln.split() for ln in header) if w[0] == "property"]
    n = next(int(ln.split()[2]) for ln in header if ln.startswith("element vertex"))
    return np.frombuffer(raw[end:], dtype=np.dtype(props), count=n)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scale", default="1", help="predict --scale (default 1: 0.5 doubles the median depth error)")
    ap.add_argument("--checkpoint", default="raft_stereo_tiny-synth")
    ap.add_argument("--out", default=str(ROOT / "docs" / "pointcloud_motorcycle.png"))
    ap.add_argument("--points", type=int, default=30000, help="points drawn per cloud (a random subset)")
    args = ap.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cststereo import io
    from cststereo.cli import main as cli
    from cststereo.data.datasets import _MOTORCYCLE_CALIB as C
    from cststereo.geometry import depth_from_disparity, point_cloud, read_calib
    from skimage import data as skdata

    left, right, gt = skdata.stereo_motorcycle()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        io.write_image(tmp / "motorcycle_L.png", left)
        io.write_image(tmp / "motorcycle_R.png", right)
        (tmp / "calib.txt").write_text(
            f"cam0=[{C['focal']} 0 {C['cx']}; 0 {C['focal']} {C['cy']}; 0 0 1]\n"
            f"cam1=[{C['focal']} 0 {C['cx'] + C['doffs']}; 0 {C['focal']} {C['cy']}; 0 0 1]\n"
            f"doffs={C['doffs']}\nbaseline={C['baseline']}\nwidth={C['width']}\nheight={C['height']}\n"
            "ndisp=70\nvmin=5\nvmax=70\n")
        argv = ["predict", "-c", args.checkpoint, "--left", str(tmp / "motorcycle_L.png"),
                "--right", str(tmp / "motorcycle_R.png"), "--out", str(tmp / "pred"), "--calib", str(tmp / "calib.txt"),
                "--ply", "--scale", args.scale, "--no-progress"]
        print("cststereo " + " ".join(argv))
        assert cli(argv) == 0
        cloud = _read_ply(tmp / "pred" / "motorcycle_L.ply")
        depth = io.read_pfm(tmp / "pred" / "motorcycle_L_depth.pfm")
        calib = read_calib(tmp / "calib.txt")
    gt_depth, gt_known = depth_from_disparity(np.where(np.isfinite(gt), gt, 0), calib)
    both = gt_known & np.isfinite(depth)
    err = np.abs(depth[both] - gt_depth[both])
    rel = err / gt_depth[both]
    print(f"depth error vs ground truth on {both.mean() * 100:.1f} % of the pixels: "
          f"median {np.median(err) * 100:.1f} cm, "
          f"mean {err.mean() * 100:.1f} cm, median relative {np.median(rel) * 100:.2f} %, "
          f"share within 5 %: {(rel < 0.05).mean() * 100:.1f} %")
    gt_pts, gt_idx = point_cloud(gt_depth, calib, gt_known)
    rgb = left.reshape(-1, 3)

    rng = np.random.default_rng(0)
    fig = plt.figure(figsize=(11, 5.2))
    pred_pts = np.stack([cloud["x"], cloud["y"], cloud["z"]], 1)
    pred_rgb = np.stack([cloud["red"], cloud["green"], cloud["blue"]], 1)
    panels = ((f"predicted ({args.checkpoint}, --scale {args.scale})", pred_pts, pred_rgb),
              ("ground truth disparity", gt_pts, rgb[gt_idx]))
    for k, (title, pts, col) in enumerate(panels):
        pick = rng.choice(len(pts), size=min(args.points, len(pts)), replace=False)
        p, c = pts[pick], col[pick]
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        # camera axes x right, y down, z forward -> plot (x, z, -y) so that up is up
        ax.scatter(p[:, 0], p[:, 2], -p[:, 1], c=c / 255.0, s=0.6, linewidths=0, depthshade=False)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("depth z [m]")
        ax.set_zlabel("up -y [m]")
        ax.set_ylim(1.5, 5.0)
        ax.view_init(elev=18, azim=-62)
        ax.set_title(title, fontsize=10)
    fig.suptitle("Motorcycle (Middlebury 2014, 500x741 copy in scikit-image): cststereo predict --calib --ply")
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
