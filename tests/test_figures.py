"""The evaluation figures carry their numbers and keep their text inside the image.

Oracles, all measured on the written PNG and never on the drawing code's own layout:
- bar lengths and error-bar lengths are pixel runs of the bar's exact colour and of exact black; the
  pixels per score unit come from the bars themselves (a 60 bar is 3 times a 20 bar), so an error bar's
  length in units is checked against the interval that was passed in;
- "the text fits": every word of a caption, title or value label is rendered on its own with
  ``cv2.putText`` at the figure's font and scale, and its dark pixels counted; the figure's caption band
  must hold that much ink (Hershey glyphs drawn at integer origins are the same pixels wherever they
  are, so a cut or missing word shows as missing ink), and the outer margin must stay blank;
- the panels of the four-embodiment figure are found as regions of the test image's grey and must each
  hold their embodiment's colour and none of the others'.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from ctjax.embodiments import NAVITRACE_NAMES
from ctjax.eval import figures, stats, tables
from ctjax.eval import navitrace as nt
from ctjax.eval.report import BenchmarkReport

LONG = ("This caption is deliberately long: it says which seeds the bars average over, what the error bars "
        "are, how the score is calibrated, and then a few more words so that it needs three or four lines "
        "at the width of a one-panel chart, where a figure that does not wrap would cut it mid-sentence.")


def load(path) -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)


def ink(img: np.ndarray) -> np.ndarray:
    """Dark pixels: text and black lines (no palette colour or grid grey is this dark in every channel)."""
    return img.max(axis=-1) < 128


def word_ink(text: str, scale: float) -> int:
    """Dark pixels of ``text`` drawn word by word, each alone on a white canvas."""
    total = 0
    for word in text.split():
        (w, h), base = cv2.getTextSize(word, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        canvas = np.full((h + base + 10, w + 10, 3), 255, np.uint8)
        cv2.putText(canvas, word, (5, h + 5), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
        total += int(ink(canvas).sum())
    return total


def caption_band(img: np.ndarray) -> np.ndarray:
    """The rows under the last run of >= 14 blank rows (the caption), margin excluded."""
    blank = ~(img < 250).any(axis=(1, 2))
    inner = range(figures.MARGIN, img.shape[0] - figures.MARGIN)
    run, start = 0, None
    for y in inner:
        run = run + 1 if blank[y] else 0
        if run >= 14:
            start = y + 1
    assert start is not None, "no blank band before a caption"
    return img[start:img.shape[0] - figures.MARGIN]


def assert_margin_blank(img: np.ndarray) -> None:
    m = figures.MARGIN - 2
    for edge in (img[:m], img[-m:], img[:, :m], img[:, -m:]):
        assert (edge == 255).all(), "something is drawn into the margin (cut at the edge)"


def boxes(img: np.ndarray, color) -> list[tuple[int, int, int, int]]:
    """Bounding boxes (x0, y0, x1, y1) of the connected regions of exactly ``color``, left to right."""
    mask = (img == np.asarray(color, np.uint8)).all(axis=-1).astype(np.uint8)
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((3, 1), np.uint8))  # across a 1-px error bar
    n, _, st, _ = cv2.connectedComponentsWithStats(mask, connectivity=4)
    out = [(int(x), int(y), int(x + w - 1), int(y + h - 1)) for x, y, w, h, a in st[1:] if a >= 20]
    return sorted(out)


def black_run(row: np.ndarray, x: int) -> tuple[int, int]:
    """The run of exact black pixels of ``row`` that contains column ``x``."""
    black = (row == 0).all(axis=-1)
    assert black[x], f"no black at column {x}"
    a = b = x
    while a > 0 and black[a - 1]:
        a -= 1
    while b < len(row) - 1 and black[b + 1]:
        b += 1
    return a, b


def _rows(scores, emb="Human", cats=("Visibility",)):
    return [nt.ScoredRow(str(i), emb, cats, s) for i, s in enumerate(scores)]


@pytest.fixture()
def table():
    # three model rows (PALETTE[0..2] by figures.method_colors) with means 60, 20, -20
    return tables.build_table({"A": _rows([50.0, 70.0]), "B": _rows([20.0]), "C": _rows([-20.0])})


def test_bars_values_error_bars_and_caption(tmp_path, table):
    iv = {"A": {tables.TOTAL: (50.0, 70.0)}, "B": {tables.TOTAL: (15.0, 30.0)}}
    p = figures.bar_chart(table, tmp_path / "bars.png", columns=[tables.TOTAL], intervals=iv, title="Score",
                          caption=LONG)
    img = load(p)
    assert img.shape[1] <= 800 and img.shape[0] <= 600  # one panel of three rows: a small image
    assert_margin_blank(img)
    (a,), (b,), (c,) = (boxes(img, figures.PALETTE[k]) for k in range(3))
    len_a, len_b, len_c = (bx[2] - bx[0] for bx in (a, b, c))  # pixel distance from the zero line
    assert len_a == pytest.approx(3 * len_b, abs=2) and len_c == pytest.approx(len_b, abs=2)
    zero = a[0]
    assert abs(b[0] - zero) <= 1 and abs(c[2] - zero) <= 1  # C goes left from the same zero
    px = len_a / 60.0  # pixels per score unit, from the bars
    for box, (lo, hi) in ((a, (50, 70)), (b, (15, 30))):
        yc = (box[1] + box[3]) // 2  # the error bar crosses the bar's centre row
        x0, x1 = black_run(img[yc], box[2])
        assert (x1 - x0) / px == pytest.approx(hi - lo, abs=2.5 / px)
        assert x0 == pytest.approx(zero + lo * px, abs=2) and x1 == pytest.approx(zero + hi * px, abs=2)
        caps = (img[yc - figures.CAP_HALF:yc + figures.CAP_HALF + 1, x0] == 0).all(axis=-1)
        assert caps.all()  # end caps
    yc = (c[1] + c[3]) // 2
    assert not (img[yc, c[0]:c[2] + 1] == 0).all(axis=-1).any()  # no interval, no error bar
    assert (img[c[1]:c[3] + 1, c[0]:c[2] + 1] == figures.PALETTE[2]).all()
    for box, text, right in ((a, "60.0", zero + 70 * px), (b, "20.0", zero + 30 * px), (c, "-20.0", zero)):
        x = int(round(max(box[2], right))) + 2  # the value label right of the bar / error bar
        band = img[box[1] - 6:box[3] + 7, x:x + 60]
        assert int(ink(band).sum()) == pytest.approx(word_ink(text, figures.TEXT_SCALE), rel=0.03)
    cap = caption_band(img)
    assert int(ink(cap).sum()) == pytest.approx(word_ink(LONG, figures.CAPTION_SCALE), rel=0.02)
    (w_one, _), _ = cv2.getTextSize(LONG, cv2.FONT_HERSHEY_SIMPLEX, figures.CAPTION_SCALE, 1)
    lines = np.diff(np.concatenate([[0], ink(cap).any(axis=1).astype(int)])) == 1  # text lines start
    assert w_one > img.shape[1] and lines.sum() >= math.ceil(w_one / img.shape[1])  # wrapped, not cut


def test_no_intervals_no_error_bars(tmp_path, table):
    img = load(figures.bar_chart(table, tmp_path / "plain.png", columns=[tables.TOTAL]))
    for k in range(3):
        (x0, y0, x1, y1), = boxes(img, figures.PALETTE[k])
        assert (img[y0:y1 + 1, x0:x1 + 1] == figures.PALETTE[k]).all()


def test_many_columns_go_on_blocks_and_long_labels_wrap(tmp_path):
    methods = {f"method number {k} with a rather long descriptive name": _rows([10.0 * k]) for k in range(1, 7)}
    t = tables.build_table(methods)
    img = load(figures.bar_chart(t, tmp_path / "all.png", max_panels=4, max_label_width=200))
    assert_margin_blank(img)
    assert img.shape[1] <= 1000  # four panels a block, the labels wrapped to 200 px
    # 12 columns at 4 a block: 3 blocks; each model row's colour appears once per panel that has a value
    visibility = t["columns"].index("Visibility")  # the one category with values (and Total, Human)
    assert visibility > 0
    assert len(boxes(img, figures.PALETTE[0])) == 3  # Total, Human, Visibility


def test_seeds_chart_error_bars_are_the_seed_std(tmp_path):
    tabs = [tables.build_table({"M": _rows([v]), "one seed": _rows([40.0])}) for v in (10.0, 20.0, 30.0)]
    agg = stats.aggregate_seeds(tabs, labels=[0, 1, 2])
    for r in agg["rows"][1:]:  # "one seed" in seed 0 only
        r["n"] = {c: (1 if n else 0) for c, n in r["n"].items()}
        r["std"] = {c: math.nan for c in r["std"]}
    img = load(figures.seeds_bar_chart(agg, tmp_path / "seeds.png", columns=[tables.TOTAL]))
    assert_margin_blank(img)
    (m,), (o,) = boxes(img, figures.PALETTE[0]), boxes(img, figures.PALETTE[1])
    px = (m[2] - m[0]) / 20.0  # mean of 10, 20, 30
    assert (o[2] - o[0]) / px == pytest.approx(40.0, abs=1.5 / px)
    x0, x1 = black_run(img[(m[1] + m[3]) // 2], m[2])
    assert (x1 - x0) / px == pytest.approx(2 * 10.0, abs=2.5 / px)  # mean +- std, std of (10, 20, 30) = 10
    yo = (o[1] + o[3]) // 2
    assert not (img[yo, o[0]:o[2] + 1] == 0).all(axis=-1).any()  # one seed: no spread drawn
    cap = caption_band(img)
    assert int(ink(cap).sum()) > 0.9 * word_ink("Bars: mean over seeds 0, 1, 2; error bars:", figures.CAPTION_SCALE)


def test_intervals_chart_bars_at_the_estimate(tmp_path):
    res = {"comparison": "A - B", "level": 0.95, "n_boot": 100,
           "columns": {tables.TOTAL: {"estimate": 5.0, "lo": -2.0, "hi": 12.0}}}
    img = load(figures.intervals_chart({"0": [res], "1": [dict(res, columns={tables.TOTAL: {
        "estimate": 10.0, "lo": 4.0, "hi": 16.0}})]}, tmp_path / "iv.png", columns=[tables.TOTAL]))
    b0, b1 = sorted(boxes(img, figures.PALETTE[0]), key=lambda b: b[1])  # both seeds: one colour
    px = (b1[2] - b1[0]) / 10.0
    assert (b0[2] - b0[0]) / px == pytest.approx(5.0, abs=1.5 / px)
    x0, x1 = black_run(img[(b0[1] + b0[3]) // 2], b0[2])
    assert (x1 - x0) / px == pytest.approx(14.0, abs=2.5 / px)
    assert x0 < b0[0]  # the interval reaches below 0, left of the bar's start


def test_object_selection_chart_only_when_reported(tmp_path, table):
    assert figures.object_selection_chart(table, tmp_path / "sel.png") is None
    assert not (tmp_path / "sel.png").exists()
    for r, acc in zip(table["rows"], (0.75, 0.5, 0.25)):
        r["object_selection"] = acc  # as a share; the figure shows percent
    img = load(figures.object_selection_chart(table, tmp_path / "sel.png"))
    assert_margin_blank(img)
    first = [boxes(img, figures.PALETTE[k])[0] for k in range(3)]  # the leftmost panel: object selection
    lens = [b[2] - b[0] for b in first]
    assert lens[0] == pytest.approx(3 * lens[2], abs=2) and lens[1] == pytest.approx(2 * lens[2], abs=2)
    label = first[0][2] + 2
    band = img[first[0][1] - 6:first[0][3] + 7, label:label + 60]
    assert int(ink(band).sum()) == pytest.approx(word_ink("75.0", figures.TEXT_SCALE), rel=0.03)


def test_four_embodiments_grid_caption_and_colours(tmp_path):
    img = np.full((64, 64, 3), 128, np.uint8)
    traces = np.array([[[32.0, 63.5], [8.0 + 16 * e, 8.0]] for e in range(4)])  # fan from the bottom centre
    instruction = ("walk through the hall and make your way to the red chair next to the big window on the left "
                   "side of the room, keeping clear of the wet floor sign")
    p = figures.four_embodiments_figure(img, traces, tmp_path / "four.png", title="CrossTracer",
                                        instruction=instruction, goal_px=(40.0, 8.0))
    out = load(p)
    assert_margin_blank(out)
    grey = (out == 128).all(axis=-1).astype(np.uint8)
    n, _, st, _ = cv2.connectedComponentsWithStats(grey, connectivity=4)
    panels = sorted((tuple(s[:4]) for s in st[1:] if s[4] > 10_000), key=lambda s: (s[1], s[0]))
    assert len(panels) == 4
    assert len({x for x, *_ in panels}) == 2 and len({y for _, y, *_ in panels}) == 2  # a 2 x 2 grid
    assert all(w >= 240 for _, _, w, _ in panels)  # upscaled to about 256 px a panel
    for e, (x, y, w, h) in enumerate(panels):
        pane = out[y:y + h, x:x + w]
        for o in range(4):
            has = (pane == figures.PALETTE[o]).all(axis=-1).sum()
            assert (has > 50) if o == e else (has == 0), (e, o, has)
    top = out[figures.MARGIN:panels[0][1]]  # title, instruction and the first row's panel headers
    want = (word_ink("CrossTracer", figures.TITLE_SCALE) + word_ink(f'"{instruction}"', figures.TEXT_SCALE)
            + word_ink(NAVITRACE_NAMES[0], figures.TEXT_SCALE) + word_ink(NAVITRACE_NAMES[1], figures.TEXT_SCALE))
    assert int(ink(top).sum()) == pytest.approx(want, rel=0.03)
    with pytest.raises(ValueError, match="traces_px"):
        figures.four_embodiments_figure(img, np.zeros((5, 8, 2)), tmp_path / "x.png")


def test_wrap_keeps_every_character_within_the_width():
    text = "a " * 5 + "Supercalifragilisticexpialidocious-and-then-some " + LONG
    lines = figures.wrap(text, 120, figures.CAPTION_SCALE)
    assert "".join(lines).replace(" ", "") == text.replace(" ", "")
    for ln in lines:
        (w, _), _ = cv2.getTextSize(ln, cv2.FONT_HERSHEY_SIMPLEX, figures.CAPTION_SCALE, 1)
        assert w <= 120
    assert figures.ascii_text("mean \u00b1 std \u2264 3") == "mean +/- std <= 3"


def test_method_intervals_degenerate_where_scores_are_constant():
    emb = list(NAVITRACE_NAMES)
    s, norm = 6, 1000.0
    cats = [("Visibility",), ("Visibility",), ("Social Norms",), ("Social Norms", "Social Norms"), ("Visibility",),
            ("Social Norms",)]
    score = np.array([[10.0] * 4 if "Visibility" in c else [50.0] * 4 for c in cats])  # constant per category
    rep = BenchmarkReport(methods=["A"], sample_ids=[str(i) for i in range(s)], embodiments=emb, categories=cats,
                          raw={"A": norm * (1 - score / 100.0)}, has_gt=np.ones((s, 4), bool), normaliser=norm)
    iv = stats.method_intervals(rep, n_boot=500, seed=0)["A"]
    assert iv["Visibility"] == pytest.approx((10.0, 10.0)) and iv["Social Norms"] == pytest.approx((50.0, 50.0))
    lo, hi = iv[tables.TOTAL]
    mean = float(score.mean())  # 30: three samples of each
    assert 10.0 <= lo < mean < hi <= 50.0


def test_object_selection_chart_reads_the_benchmarks_extra_columns(tmp_path, table):
    """The benchmark's own layout (``tables.add_extra_columns``: ``row["extra"]`` in percent, tiers in
    ``table["extra_columns"]``) draws the same bars as the share given directly."""
    sel = {r["method"]: {"accuracy": acc, "predictions": 8, "correct": 0}
           for r, acc in zip(table["rows"], (75.0, 50.0, 25.0))}
    tiers = {r["method"]: {"noun": 10.0, "colour": 20.0} for r in table["rows"]}
    tables.add_extra_columns(table, sel, tiers, {"source": "candidate_goals"})
    img = load(figures.object_selection_chart(table, tmp_path / "sel.png"))
    first = [boxes(img, figures.PALETTE[k])[0] for k in range(3)]
    lens = [b[2] - b[0] for b in first]
    assert lens[0] == pytest.approx(3 * lens[2], abs=2) and lens[1] == pytest.approx(2 * lens[2], abs=2)
    # a bar of the first method in the selection panel, each category it has a score in, and each tier
    n_cats = sum(math.isfinite(table["rows"][0]["values"].get(c, math.nan)) for c in tables.CATEGORIES)
    assert len(boxes(img, figures.PALETTE[0])) == 1 + n_cats + 2
