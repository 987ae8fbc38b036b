"""Traces for image files, instructions, goal pixels and embodiments from a trained model: the library of
``ctjax predict`` (``predict_files``, ``format_predictions``, ``write_json``; the verb is
``ctjax/commands/predict.py``).

    ctjax predict RUN --image a.png [--image b.jpg ...] [--instruction "go to the door"] [--goal X Y]
                  [--embodiment wheeled legged ...] [--json out.json]

RUN is a run directory (with ``model/``) or a model directory (``ctjax.deploy.export.save_model``). Images of
any size are resized with cv2.INTER_AREA to the model size; ``--goal`` is a pixel [x, y] = [col, row] of
the given image(s). Prints, per image and embodiment, the normalised trace ([-1, 1], x = column,
y = row) and the pixel trace in the original image frame; ``--json`` writes the same as JSON.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from ctjax import safeio
from ctjax.deploy import export, inference

#: the largest image file read (a bound before decoding; /dev/zero or a FIFO is refused as not a file)
MAX_IMAGE_BYTES = 256 << 20


def read_image(path) -> np.ndarray:
    """An image file -> uint8 RGB [H, W, 3]."""
    p = Path(path)
    if p.is_dir():
        raise IsADirectoryError(f"--image: {p} is a folder; expected an image file (PNG/JPEG)")
    if not p.exists():
        raise FileNotFoundError(f"--image: {p} does not exist; expected an image file (PNG/JPEG)")
    data = safeio.read_bytes(p, max_bytes=MAX_IMAGE_BYTES, what="--image")
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    if bgr is None:
        raise ValueError(f"--image: {p} is not a readable image (PNG/JPEG expected)")
    return np.ascontiguousarray(bgr[..., ::-1])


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
    """The --json output path: its folder must exist and it must be a regular file or new (not a folder,
    device, FIFO or socket: ``safeio.check_target``)."""
    p = Path(path)
    if p.is_dir():
        raise IsADirectoryError(f"--json: {p} is a folder; expected a file name (e.g. {p / 'traces.json'})")
    safeio.check_target(p, "--json")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise FileNotFoundError(f"--json: folder {parent} does not exist (create it first, or pick another path)")
    return p


def predict_files(run, image_paths, instruction: str | None = None, goal=None, embodiments=None, *,
                  json_path=None) -> tuple[export.Model, dict]:
    """``ctjax predict``: (model, ``result_to_json`` document) for image files. Every input is checked
    before the model loads (so a typo costs no load): ``json_path``'s folder, ``goal`` (one [x, y] pixel for
    every image, finite), the images; then the model of ``run`` (a run or model directory) predicts."""
    if json_path:
        check_json_path(json_path)
    if goal is not None and (len(goal) != 2 or not all(np.isfinite(goal))):
        raise ValueError(f"--goal: expected two finite pixel coordinates X Y, got {list(goal)}")
    images = [read_image(p) for p in image_paths]
    model = export.load_model(run)
    goals = None if goal is None else [list(goal)] * len(images)
    res = inference.predict(model, images, instruction, goals, embodiments)
    return model, result_to_json(res, image_paths)


def format_predictions(doc: dict, proposer: str) -> str:
    """The text ``ctjax predict`` prints: per image its size, T_init and every embodiment's trace, in
    normalised coordinates (4 decimals) and pixels (2 decimals)."""
    lines = []
    for pred in doc["predictions"]:
        w, h = pred["image_size"]
        lines.append(f"{pred['image']} ({w}x{h}, {proposer} proposer)")
        lines.append(f"  t_init     {np.round(pred['t_init'], 4).tolist()}")
        lines.append(f"  t_init_px  {np.round(pred['t_init_px'], 2).tolist()}")
        for name, tr in pred["traces"].items():
            lines.append(f"  {name:<9}  trace     {np.round(tr['trace'], 4).tolist()}")
            lines.append(f"  {'':<9}  trace_px  {np.round(tr['trace_px'], 2).tolist()}")
    return "\n".join(lines)


def write_json(path, doc: dict) -> Path:
    """Write ``doc`` to ``path`` atomically (no half-written file under the final name; only over a regular
    file or nothing)."""
    p = check_json_path(path)
    return safeio.atomic_write_bytes(p, (json.dumps(doc, indent=1) + "\n").encode(), what="--json")
