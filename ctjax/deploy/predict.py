"""`ctjax predict`: traces for images, instructions, goal pixels and embodiments from a trained model.

    ctjax predict RUN --image a.png [--image b.jpg ...] [--instruction "go to the door"] [--goal X Y]
                  [--embodiment wheeled legged ...] [--json out.json]

RUN is a run directory (with ``model/``) or a model directory (``ctjax.deploy.export.save_model``). Images of
any size are resized with cv2.INTER_AREA to the model size; ``--goal`` is a pixel [x, y] = [col, row] of
the given image(s). Prints, per image and embodiment, the normalised trace ([-1, 1], x = column,
y = row) and the pixel trace in the original image frame; ``--json`` writes the same as JSON.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np

from ctjax import errors
from ctjax.deploy import export, inference


def read_image(path) -> np.ndarray:
    """An image file -> uint8 RGB [H, W, 3]."""
    import cv2

    p = Path(path)
    if p.is_dir():
        raise IsADirectoryError(f"--image: {p} is a folder; expected an image file (PNG/JPEG)")
    if not p.is_file():
        raise FileNotFoundError(f"--image: {p} does not exist; expected an image file (PNG/JPEG)")
    bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"--image: {p} is not a readable image (PNG/JPEG expected)")
    return np.ascontiguousarray(bgr[..., ::-1])


def add_arguments(p) -> None:
    p.add_argument("run", help="a run directory (with model/) or a model directory")
    p.add_argument("--image", action="append", required=True, help="image file (repeat for several)")
    p.add_argument("--instruction", default=None, help="language instruction (for every image)")
    p.add_argument("--goal", nargs=2, type=float, metavar=("X", "Y"), default=None,
                   help="goal pixel [x = column, y = row] of the image(s)")
    p.add_argument("--embodiment", nargs="+", default=None,
                   help="embodiment names or ids (default: all of the model's)")
    p.add_argument("--json", default=None, help="write the result as JSON to this file")


def result_to_json(res: dict, image_paths) -> dict:
    out = []
    for i, path in enumerate(image_paths):
        w, h = res["image_sizes"][i]
        out.append({
            "image": str(path),
            "image_size": [w, h],
            "t_init": res["t_init"][i].tolist(),
            "t_init_px": res["t_init_px"][i].tolist(),
            "traces": {name: {"trace": res["trace"][i, k].tolist(), "trace_px": res["trace_px"][i, k].tolist()}
                       for k, name in enumerate(res["embodiments"])},
        })
    return {"predictions": out}


def check_json_path(path) -> Path:
    """The --json output path: its folder must exist and it must not be a folder itself."""
    p = Path(path)
    if p.is_dir():
        raise IsADirectoryError(f"--json: {p} is a folder; expected a file name (e.g. {p / 'traces.json'})")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise FileNotFoundError(f"--json: folder {parent} does not exist (create it first, or pick another path)")
    return p


def run(args) -> int:
    try:
        if args.json:
            check_json_path(args.json)  # before any work, so a typo does not cost the model load
        if args.goal is not None and not all(np.isfinite(args.goal)):
            raise ValueError(f"--goal: expected two finite pixel coordinates X Y, got {list(args.goal)}")
        images = [read_image(p) for p in args.image]  # a wrong path is named before the model loads
        model = export.load_model(args.run)
        goal = None if args.goal is None else [list(args.goal)] * len(images)
        res = inference.predict(model, images, args.instruction, goal, args.embodiment)
    except (FileNotFoundError, IsADirectoryError, ValueError) as e:
        print(f"ctjax predict: error: {errors.one_line(e)}", file=sys.stderr)
        return 2
    doc = result_to_json(res, args.image)
    np.set_printoptions(precision=4, suppress=True)
    for pred in doc["predictions"]:
        w, h = pred["image_size"]
        print(f"{pred['image']} ({w}x{h}, {model.proposer} proposer)")
        print(f"  t_init     {np.round(pred['t_init'], 4).tolist()}")
        print(f"  t_init_px  {np.round(pred['t_init_px'], 2).tolist()}")
        for name, tr in pred["traces"].items():
            print(f"  {name:<9}  trace     {np.round(tr['trace'], 4).tolist()}")
            print(f"  {'':<9}  trace_px  {np.round(tr['trace_px'], 2).tolist()}")
    if args.json:
        p = check_json_path(args.json)
        tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")  # no half-written file under the final name
        tmp.write_text(json.dumps(doc, indent=1) + "\n")
        os.replace(tmp, p)
        print(f"wrote {args.json}")
    return 0
