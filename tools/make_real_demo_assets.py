"""Write the real scenes that ship inside the package for the demo (``cststereo/assets/real_demo``).

    python tools/make_real_demo_assets.py ../shared/data/real

From a folder in the generic layout with ``splits.json`` (the 27 Middlebury scenes):
  unlabelled/{left,right}/NAME.png   a few ``train`` scenes at half size, images only (no labels
                                     are shipped for them: the demo self-trains on them)
  test/{left,right}/NAME.png         every ``test`` scene at half size
  test/disp/NAME.png                 its ground truth, 16-bit PNG = disparity * 256 (0 = unknown),
                                     in pixels of the half-size images
  SOURCES.md                         origin and the citations the data's authors ask for
Resizing is the package's own (``rescale_sample``: images antialiased bilinear, labels nearest,
disparity times 0.5), so the files equal ``--dataset folder --data scale=0.5`` up to rounding of
the images to 8 bits.
"""
from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np

TRAIN_SCENES = ("mb2001_venus", "mb2001_sawtooth", "mb2005_books", "mb2005_dolls", "mb2005_laundry",
                "mb2006_baby1", "mb2006_flowerpots", "mb2006_lampshade1")
OUT = Path(__file__).resolve().parents[1] / "src" / "cststereo" / "assets" / "real_demo"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("root", help="folder with left/ right/ disp/ splits.json SOURCES.md")
    ap.add_argument("--scale", type=float, default=0.5)
    args = ap.parse_args()
    from PIL import Image

    from cststereo.data.registry import build_dataset

    root = Path(args.root)
    splits = json.loads((root / "splits.json").read_text())
    if OUT.exists():
        shutil.rmtree(OUT)
    for part, stems, labels in (("unlabelled", TRAIN_SCENES, False), ("test", splits["test"], True)):
        ds = build_dataset("folder", root=str(root), scale=args.scale, labels=labels)
        for sub in ("left", "right") + (("disp",) if labels else ()):
            (OUT / part / sub).mkdir(parents=True, exist_ok=True)
        for i in range(len(ds)):
            s = ds[i]
            if s.name not in stems:
                continue
            for sub, img in (("left", s.left), ("right", s.right)):
                arr = img.permute(1, 2, 0).numpy().round().clip(0, 255).astype(np.uint8)
                Image.fromarray(arr).save(OUT / part / sub / f"{s.name}.png", optimize=True)
            if labels:
                d = s.disp[0].numpy()
                ok = s.valid[0].numpy() & np.isfinite(d) & (d > 0)
                png = np.where(ok, np.round(d * 256.0), 0).clip(0, 65535).astype(np.uint16)
                Image.fromarray(png).save(OUT / part / "disp" / f"{s.name}.png")
    src = (root / "SOURCES.md").read_text()
    cites = src[src.index("Licences and citations"):]
    (OUT / "SOURCES.md").write_text(
        "# Real scenes shipped for the demo\n\n"
        f"Made by `tools/make_real_demo_assets.py` from the project's 27-scene Middlebury folder at scale "
        f"{args.scale}: `unlabelled/` holds {len(TRAIN_SCENES)} scenes of its `train` split (images only: "
        f"{', '.join(TRAIN_SCENES)}), `test/` its {len(splits['test'])} `test` scenes "
        f"({', '.join(splits['test'])}) with ground truth as 16-bit PNG (disparity * 256, 0 = unknown) in "
        "pixels of these half-size images.\n\n" + cites)
    total = sum(p.stat().st_size for p in OUT.rglob("*") if p.is_file())
    print(f"wrote {OUT} ({total / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()
