"""`ctjax viz`: look at a generated dataset.

Writes PNG contact sheets (RGB with start and goal pixels, colour-coded Mapillary labels with a legend,
depth, bird's-eye map) and a rerun recording (`dataset.rrd`, one timeline step per sample: image,
segmentation with the class names as annotation context, depth, top-down map, start/goal points, the
instruction and categories), so a person can check what was made.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import rerun as rr

from data_pipeline import dataset as D
from data_pipeline import scenes as S

# Cityscapes-like colours for the common classes; the rest get a fixed pseudo-random colour.
_FIXED = {"Road": (128, 64, 128), "Sidewalk": (244, 35, 232), "Bike Lane": (128, 196, 128),
          "Crosswalk - Plain": (250, 250, 250), "Curb Cut": (255, 200, 0), "Parking": (250, 170, 160),
          "Pedestrian Area": (196, 160, 120), "Curb": (196, 196, 196), "Building": (70, 70, 70),
          "Wall": (102, 102, 156), "Terrain": (152, 251, 152), "Vegetation": (107, 142, 35), "Sky": (70, 130, 180),
          "Water": (0, 60, 200), "Sand": (230, 210, 130), "Snow": (235, 250, 255), "Person": (220, 20, 60),
          "Bicyclist": (255, 0, 100), "Car": (0, 0, 142), "Bench": (160, 80, 0), "Trash Can": (140, 140, 20),
          "Pole": (153, 153, 153), "Street Light": (210, 210, 90), "Fire Hydrant": (255, 0, 0),
          "Barrier": (90, 120, 150), "Mailbox": (33, 33, 200), "Ground Animal": (160, 0, 160)}


def palette() -> np.ndarray:
    """u8[256,3] colour per Mapillary id (ids >= 65 black)."""
    rng = np.random.default_rng(1234)
    pal = np.zeros((256, 3), np.uint8)
    pal[: S.NUM_LABELS] = rng.integers(40, 256, (S.NUM_LABELS, 3))
    for name, c in _FIXED.items():
        pal[S.label_id(name)] = c
    return pal


def colour_depth(depth: np.ndarray, max_m: float = 20.0) -> np.ndarray:
    """RGB u8 image of a z-depth map (0 = no hit shown black)."""
    d = np.clip(depth / max_m, 0, 1)
    im = cv2.applyColorMap((255 * (1 - d)).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1]
    im[depth <= 0] = 0
    return im


def _mark(im, px, colour, scale):
    x, y = (np.asarray(px) * scale).astype(int)
    cv2.circle(im, (int(x), int(y)), max(2, im.shape[0] // 48), colour, -1)
    return im


def contact_sheets(ds: D.Dataset, indices, out: Path, tile: int = 192) -> list[Path]:
    """Write `rgb.png`, `labels.png`, `depth.png`, `topdown.png` grids (plus `legend.png`) for `indices`."""
    out.mkdir(parents=True, exist_ok=True)
    pal = palette()
    cols = int(np.ceil(np.sqrt(len(indices))))
    rows = int(np.ceil(len(indices) / cols))
    sheets = {k: np.zeros((rows * tile, cols * tile, 3), np.uint8) for k in ("rgb", "labels", "depth", "topdown")}
    present = set()
    for n, i in enumerate(indices):
        s = ds[int(i)]
        R = s["rgb"].shape[0]
        sc = tile / R
        rgb = cv2.resize(s["rgb"], (tile, tile), interpolation=cv2.INTER_NEAREST).copy()
        _mark(rgb, s["start_px"], (0, 255, 0), sc)
        _mark(rgb, s["goal_px"], (255, 0, 0), sc)
        cv2.putText(rgb, f"{int(s['index'])} {s['layout']}", (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 0), 1)
        seg = cv2.resize(pal[s["seg"]], (tile, tile), interpolation=cv2.INTER_NEAREST)
        present |= set(np.unique(s["seg"]).tolist())
        dep = cv2.resize(colour_depth(s["depth"]), (tile, tile), interpolation=cv2.INTER_NEAREST)
        td = cv2.resize(pal[s["topdown"][::-1]], (tile, tile), interpolation=cv2.INTER_NEAREST)  # y up
        r, c = divmod(n, cols)
        for k, im in (("rgb", rgb), ("labels", seg), ("depth", dep), ("topdown", td)):
            sheets[k][r * tile:(r + 1) * tile, c * tile:(c + 1) * tile] = im
    paths = []
    for k, im in sheets.items():
        p = out / f"{k}.png"
        cv2.imwrite(str(p), im[..., ::-1])
        paths.append(p)
    ids = sorted(present)
    leg = np.full((18 * len(ids) + 4, 220, 3), 255, np.uint8)
    for j, lid in enumerate(ids):
        leg[4 + 18 * j: 18 + 18 * j, 4:24] = pal[lid]
        cv2.putText(leg, f"{lid} {S.ID2LABEL.get(int(lid), '?')}", (30, 16 + 18 * j), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (0, 0, 0), 1)
    cv2.imwrite(str(out / "legend.png"), leg[..., ::-1])
    paths.append(out / "legend.png")
    return paths


def recording(ds: D.Dataset, indices, path: Path) -> Path:
    """A rerun .rrd with one `sample` timeline step per sample."""
    rec = rr.RecordingStream("ctjax_dataset")
    pal = palette()
    ctx = rr.AnnotationContext([(int(i), S.ID2LABEL[i], tuple(int(v) for v in pal[i])) for i in range(S.NUM_LABELS)])
    rec.log("camera", ctx, static=True)
    rec.log("topdown", ctx, static=True)
    for i in indices:
        s = ds[int(i)]
        rec.set_time("sample", sequence=int(s["index"]))
        rec.log("camera/rgb", rr.Image(s["rgb"]))
        rec.log("camera/seg", rr.SegmentationImage(s["seg"]))
        rec.log("camera/depth", rr.DepthImage(s["depth"], meter=1.0))
        rec.log("camera/points", rr.Points2D([s["start_px"], s["goal_px"]], colors=[(0, 255, 0), (255, 0, 0)],
                                             labels=["start", "goal"], radii=2.0))
        rec.log("topdown/map", rr.SegmentationImage(s["topdown"][::-1]))
        rec.log("task", rr.TextDocument(f"{s['instruction']}\n\ncategories: {', '.join(s['categories'])}\n"
                                        f"layout: {s['layout']}, split: {s['split']}"))
    path.parent.mkdir(parents=True, exist_ok=True)
    rec.save(str(path))
    rec.flush()
    return path


def visualize(data, out, *, num: int = 16, split: str | None = None, rrd: bool = True) -> list[Path]:
    """``ctjax viz``: contact sheets (and, with ``rrd``, ``dataset.rrd``) of the first ``num`` samples of the
    dataset ``data`` (of one ``split`` if given) in folder ``out``; returns the paths written."""
    out = Path(out)
    if num < 1:
        raise ValueError(f"--num: expected >= 1, got {num}")
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out {out}: exists and is not a folder; expected an output folder")
    ds = D.open(data)
    idx = np.arange(len(ds)) if split is None else ds.split_indices(split)
    if len(idx) == 0:
        raise D.DatasetError(f"--split {split}: no samples in {data}")
    idx = idx[:num]
    paths = contact_sheets(ds, idx, out)
    if rrd:
        paths.append(recording(ds, idx, out / "dataset.rrd"))
    return paths
