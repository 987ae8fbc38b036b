"""The backbone tokenizer on every ``tokenizers`` release we allow (0.15 through 1.x).

The oracle is a hand-made BERT vocabulary whose ids are written out by hand below: WordPiece splits,
[CLS]/[SEP] framing, right padding with [PAD] and longest-first truncation that keeps [SEP]. The test
needs no download, no torch and no transformers, so ``.ci/run`` also runs it in the runtime-only venv,
where the resolver picks the newest ``tokenizers`` (1.x); the test venv's transformers pins 0.x.
"""
import json

import numpy as np
import pytest
from tokenizers import Tokenizer

from ctjax.models import bert

VOCAB = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "go", "to", "the", "red", "door", "walk", "##s", "car"]
ID = {w: i for i, w in enumerate(VOCAB)}


def _tokenizer_json(saved_padding: bool) -> str:
    """A tokenizer.json in the layout of MiniLM's (BertNormalizer, BertPreTokenizer, WordPiece,
    TemplateProcessing); ``saved_padding`` stores a padding/truncation of its own, as MiniLM's file does
    (128), which ``fixed_length`` must override."""
    special = {"[CLS]": {"id": "[CLS]", "ids": [ID["[CLS]"]], "tokens": ["[CLS]"]},
               "[SEP]": {"id": "[SEP]", "ids": [ID["[SEP]"]], "tokens": ["[SEP]"]}}
    return json.dumps({
        "version": "1.0",
        "truncation": {"max_length": 128, "strategy": "LongestFirst", "stride": 0} if saved_padding else None,
        "padding": ({"strategy": {"Fixed": 128}, "direction": "Right", "pad_to_multiple_of": None,
                     "pad_id": 0, "pad_type_id": 0, "pad_token": "[PAD]"} if saved_padding else None),
        "added_tokens": [{"id": ID[t], "content": t, "single_word": False, "lstrip": False, "rstrip": False,
                          "normalized": False, "special": True} for t in ("[PAD]", "[UNK]", "[CLS]", "[SEP]")],
        "normalizer": {"type": "BertNormalizer", "clean_text": True, "handle_chinese_chars": True,
                       "strip_accents": None, "lowercase": True},
        "pre_tokenizer": {"type": "BertPreTokenizer"},
        "post_processor": {"type": "TemplateProcessing",
                           "single": [{"SpecialToken": {"id": "[CLS]", "type_id": 0}},
                                      {"Sequence": {"id": "A", "type_id": 0}},
                                      {"SpecialToken": {"id": "[SEP]", "type_id": 0}}],
                           "pair": [{"SpecialToken": {"id": "[CLS]", "type_id": 0}},
                                    {"Sequence": {"id": "A", "type_id": 0}},
                                    {"SpecialToken": {"id": "[SEP]", "type_id": 0}},
                                    {"Sequence": {"id": "B", "type_id": 1}},
                                    {"SpecialToken": {"id": "[SEP]", "type_id": 1}}],
                           "special_tokens": special},
        "decoder": {"type": "WordPiece", "prefix": "##", "cleanup": True},
        "model": {"type": "WordPiece", "unk_token": "[UNK]", "continuing_subword_prefix": "##",
                  "max_input_chars_per_word": 100, "vocab": ID},
    })


@pytest.mark.parametrize("saved_padding", [False, True])
def test_fixed_length_ids_by_hand(saved_padding):
    tok = bert.fixed_length(Tokenizer.from_str(_tokenizer_json(saved_padding)), 8, ID["[PAD]"])
    enc = tok.encode_batch(["Go to the RED door", "walks to the car car car car car car", "", "go zebra"])
    ids = np.asarray([e.ids for e in enc])
    mask = np.asarray([e.attention_mask for e in enc])
    C, S, P, U = ID["[CLS]"], ID["[SEP]"], ID["[PAD]"], ID["[UNK]"]
    want = np.array([
        [C, ID["go"], ID["to"], ID["the"], ID["red"], ID["door"], S, P],  # lowercased, padded right
        [C, ID["walk"], ID["##s"], ID["to"], ID["the"], ID["car"], ID["car"], S],  # cut, [SEP] kept
        [C, S, P, P, P, P, P, P],
        [C, ID["go"], U, S, P, P, P, P],  # an unknown word is [UNK]
    ])
    np.testing.assert_array_equal(ids, want)
    np.testing.assert_array_equal(mask, (want != P).astype(mask.dtype))


def test_fixed_length_is_reusable_across_lengths():
    """Two lengths from one file: neither configuration leaks into the other."""
    src = _tokenizer_json(True)
    a = bert.fixed_length(Tokenizer.from_str(src), 4, 0).encode_batch(["go to the red door"])[0].ids
    b = bert.fixed_length(Tokenizer.from_str(src), 10, 0).encode_batch(["go to the red door"])[0].ids
    assert list(a) == [ID["[CLS]"], ID["go"], ID["to"], ID["[SEP]"]]
    assert list(b) == [ID["[CLS]"], ID["go"], ID["to"], ID["the"], ID["red"], ID["door"], ID["[SEP]"], 0, 0, 0]

