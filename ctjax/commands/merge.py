"""`ctjax merge`: check and merge a dataset made in parts (``data_pipeline.merge.merge_steps``).
Exit status 1 (and the list of problems on stderr) when a part is missing, duplicated or damaged."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from data_pipeline import merge as MG


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, type=Path, help="dataset directory made in parts (--shards A:B)")
    p.add_argument("--step", choices=("generate", "label", "all"), default="all",
                   help="which step's parts to check and merge (default: generate, then label if any label part)")
    p.add_argument("--no-verify", action="store_true", help="do not hash the shard files")


def run(args) -> int:
    try:
        for step, s in MG.merge_steps(args.data, args.step, verify=not args.no_verify):
            print(f"{step}: {s['shards']} shards verified; merged parts: {', '.join(s['parts']) or 'none'}")
    except MG.MergeError as e:
        print(str(e), file=sys.stderr)
        return 1
    return 0
