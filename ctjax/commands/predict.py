"""`ctjax predict`: traces for images, instructions, goal pixels and embodiments
(``ctjax.deploy.predict.predict_files``).

    ctjax predict RUN --image a.png [--image b.jpg ...] [--instruction "go to the door"] [--goal X Y]
                  [--embodiment wheeled legged ...] [--json out.json]
"""

from __future__ import annotations

import argparse

from ctjax.deploy import predict as P
from ctjax.errors import utf8_text


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", help="a run directory (with model/) or a model directory")
    p.add_argument("--image", action="append", required=True, help="image file (repeat for several)")
    p.add_argument("--instruction", type=utf8_text, default=None, help="language instruction (for every image)")
    p.add_argument("--goal", nargs=2, type=float, metavar=("X", "Y"), default=None,
                   help="goal pixel [x = column, y = row] of the image(s)")
    p.add_argument("--embodiment", nargs="+", default=None,
                   help="embodiment names or ids (default: all of the model's)")
    p.add_argument("--json", default=None, help="write the result as JSON to this file")


def run(args) -> int:
    model, doc = P.predict_files(args.run, args.image, args.instruction, args.goal, args.embodiment,
                                 json_path=args.json)
    print(P.format_predictions(doc, model.proposer))
    if args.json:
        P.write_json(args.json, doc)
        print(f"wrote {args.json}")
    return 0
