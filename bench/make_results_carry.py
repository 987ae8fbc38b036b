"""Pack the pretrained MiniLM-L6 backbone for a GPU call of the results protocol (bench/results_gpu.sh).

A GPU call carries at most 64 MiB and MuJoCo's wheels take 34 MB of it, so the 91 MB float32 checkpoint
cannot travel as it is. This writes ``.minilm16/``: the encoder weights in float16 (relative rounding
2^-11 of each weight; upcast to float32 again on the GPU machine) and of the 30,522-row word-embedding
table only the rows of the WordPiece ids our instructions can use (every id of the tokenized words of
data_pipeline's string literals and of the instructions of the datasets named), float32; the other rows
are zero on the GPU machine, and ``results_gpu.sh`` refuses a dataset whose instructions need one.

    python bench/make_results_carry.py [DATASET ...]          # -> .minilm16/ (git-ignored)
    python bench/make_results_carry.py --unpack .minilm16 /tmp/minilm   # on the GPU machine
"""

from __future__ import annotations

import ast
import json
import shutil
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
EMB = "embeddings.word_embeddings.weight"


def _literal_words() -> set[str]:
    words: set[str] = set()
    for f in (ROOT / "data_pipeline").glob("*.py"):
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.Constant) and isinstance(node.value, str):
                words.update(node.value.replace("{", " ").replace("}", " ").split())
    return words


def pack(datasets: list[str], out: Path) -> None:
    from safetensors.numpy import load_file, save_file
    from tokenizers import Tokenizer

    from ctjax.models import bert
    from data_pipeline import dataset

    src = bert.resolve_path("minilm")
    tok = Tokenizer.from_file(str(src / "tokenizer.json"))
    texts = sorted(_literal_words())
    for d in datasets:
        texts += [m["instruction"] for m in dataset.open(d).meta(None)]
    ids = set(range(0, 1000))  # [PAD], [UNK], [CLS], [SEP], [MASK], punctuation, digits
    for i in range(0, len(texts), 512):
        for enc in tok.encode_batch(texts[i:i + 512]):
            ids.update(enc.ids)
    keep = np.array(sorted(ids), np.int64)
    w = load_file(str(src / "model.safetensors"))
    packed = {k: (v.astype(np.float16) if v.dtype == np.float32 and k != EMB else v) for k, v in w.items() if k != EMB}
    packed["word_rows"] = w[EMB][keep].astype(np.float32)
    packed["word_ids"] = keep
    out.mkdir(exist_ok=True)
    save_file(packed, str(out / "packed.safetensors"))
    for name in ("config.json", "tokenizer.json"):
        shutil.copy(src / name, out / name)
    (out / "packed.json").write_text(json.dumps({"vocab_rows": int(w[EMB].shape[0]), "kept_rows": int(len(keep)),
                                                 "datasets": datasets}))
    print(f"{out}: kept {len(keep)} of {w[EMB].shape[0]} embedding rows; "
          f"{sum(p.stat().st_size for p in out.iterdir()) / 2**20:.1f} MiB")


def unpack(src: Path, out: Path) -> None:
    from safetensors.numpy import load_file, save_file

    p = load_file(str(src / "packed.safetensors"))
    info = json.loads((src / "packed.json").read_text())
    rows, ids = p.pop("word_rows"), p.pop("word_ids")
    emb = np.zeros((info["vocab_rows"], rows.shape[1]), np.float32)
    emb[ids] = rows
    full = {k: (v.astype(np.float32) if v.dtype == np.float16 else v) for k, v in p.items()}
    full[EMB] = emb
    out.mkdir(parents=True, exist_ok=True)
    save_file(full, str(out / "model.safetensors"))
    for name in ("config.json", "tokenizer.json"):
        shutil.copy(src / name, out / name)
    np.save(out / "kept_ids.npy", ids)


if __name__ == "__main__":
    if sys.argv[1:2] == ["--unpack"]:
        unpack(Path(sys.argv[2]), Path(sys.argv[3]))
    else:
        pack(sys.argv[1:], ROOT / ".minilm16")
