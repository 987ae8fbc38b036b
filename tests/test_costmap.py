"""Cost maps (paper eqs. 7-12) against a brute-force re-implementation and the NaviTrace table."""

from __future__ import annotations

import csv
import tomllib

import numpy as np
import pytest

from data_pipeline import costmap as cm
from ctjax.embodiments import EMBODIMENTS


def _blob_seg(h, w, seed, classes):
    rng = np.random.default_rng([seed, 0])
    seg = np.full((h, w), classes[0], np.uint8)
    for _ in range(6):
        c = rng.choice(classes)
        r0, c0 = rng.integers(0, h), rng.integers(0, w)
        rr, cc = np.mgrid[:h, :w]
        seg[(rr - r0) ** 2 + (cc - c0) ** 2 < rng.integers(4, 40)] = c
    return seg


def _brute_cost(seg, table, params):
    """Direct transcription of eqs. 8-12 with O((HW)^2) distances between pixel centres."""
    h, w = seg.shape
    free, rho = table
    trav = np.array([[(s in free) or (s in rho) for s in row] for row in seg])
    rr, cc = np.mgrid[:h, :w]
    pts = np.stack([rr.ravel(), cc.ravel()], 1).astype(float)
    d = np.sqrt(((pts[:, None, :] - pts[None, :, :]) ** 2).sum(-1))
    scale = w / params.reference_width if params.reference_width else 1.0
    out = np.zeros((h, w))
    t = trav.ravel()
    for i in range(h * w):
        s = seg.ravel()[i]
        if t[i]:
            dfree = d[i, ~t].min() if (~t).any() else np.inf
            base = 0.0 if s in free else rho[s]
            out.ravel()[i] = base + params.lambda_ext * max(0.0, 1 - dfree / (params.d_max * scale))
        else:
            dobs = d[i, t].min() if t.any() else np.inf
            out.ravel()[i] = params.c_obs + params.beta * min(1.0, dobs / (params.d_int * scale))
    return np.clip(out, *params.clip)


@pytest.mark.parametrize("emb", EMBODIMENTS)
def test_cost_map_matches_bruteforce(emb):
    cfg = cm.load_cost_config()
    k = cfg.get(emb)
    classes = [cm.CLASS_ID[n] for n in ("Sidewalk", "Road", "Building", "Car", "Curb", "Terrain", "Sand")]
    seg = _blob_seg(23, 31, seed=EMBODIMENTS.index(emb), classes=classes)
    got = cm.cost_map(seg, emb, cfg)
    want = _brute_cost(seg, (set(k.free), k.rho), cfg.params)
    assert got.dtype == np.float32 and got.shape == seg.shape
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_agnostic_only_hard_obstacles():
    cfg = cm.load_cost_config()
    base, trav = cm.class_tables("agnostic", cfg)
    pen = cm.read_navitrace_penalties()
    for cid, name in enumerate(cm.CLASS_NAMES):
        hard = all(pen[e][name] >= 600 for e in EMBODIMENTS)
        assert trav[cid] == (not hard), name
        assert base[cid] == (cfg.params.c_obs if hard else 0.0)
    seg = _blob_seg(20, 20, 3, [cm.CLASS_ID[n] for n in ("Road", "Wall", "Sand")])
    want = _brute_cost(seg, ({i for i in range(cm.NUM_CLASSES) if trav[i]}, {}), cfg.params)
    np.testing.assert_allclose(cm.cost_map(seg, "agnostic", cfg), want, atol=1e-5)


def test_packaged_toml_is_the_documented_derivation():
    """costs.toml == rule(NaviTrace TSV): 0 free, 0<p<600 soft with rho=p/1000, p>=600 obstacle."""
    with open(cm.DEFAULT_COSTS_TOML, "rb") as f:
        raw = tomllib.load(f)
    with open(cm.NAVITRACE_TSV, newline="") as f:
        rows = list(csv.DictReader(f, delimiter="\t"))
    cols = {"human": "Human", "legged": "Legged Robot", "wheeled": "Wheeled Robot", "bicycle": "Bicycle"}
    for e, col in cols.items():
        tbl = raw["embodiments"][e]
        for row in rows:
            p, name = int(row[col]), row["category"]
            if p == 0:
                assert name in tbl["free"] and name not in tbl["soft"]
            elif p < 600:
                assert tbl["soft"][name] == pytest.approx(p / 1000) and name not in tbl["free"]
            else:
                assert name not in tbl["free"] and name not in tbl["soft"]
    # the class ids of the TSV agree with the Vistas label file
    assert [r["category"] for r in rows] == list(cm.CLASS_NAMES)


def test_embodiment_ordering_makes_sense():
    """Road is free for the bicycle, soft for a human; sidewalk the reverse (NaviTrace)."""
    seg = np.full((8, 40), cm.CLASS_ID["Sidewalk"], np.uint8)
    seg[:, 20:] = cm.CLASS_ID["Road"]
    hum = cm.cost_map(seg, "human")
    bic = cm.cost_map(seg, 3)
    assert hum[4, 30] > hum[4, 5] and bic[4, 5] > bic[4, 30]
    assert (cm.cost_maps(seg).shape) == (4, 8, 40)


def test_all_traversable_and_all_obstacle_edges():
    cfg = cm.load_cost_config()
    seg = np.full((5, 6), cm.CLASS_ID["Sidewalk"], np.uint8)
    np.testing.assert_array_equal(cm.cost_map(seg, "human", cfg), 0.0)
    seg[:] = cm.CLASS_ID["Wall"]
    np.testing.assert_allclose(cm.cost_map(seg, "human", cfg), min(cfg.params.clip[1], cfg.params.c_obs + cfg.params.beta))


def test_bad_inputs_raise_naming_field():
    with pytest.raises(ValueError, match="seg"):
        cm.cost_map(np.full((4, 4), 65, np.uint8), "human")
    with pytest.raises(TypeError, match="seg"):
        cm.cost_map(np.zeros((4, 4), np.float32), "human")
    with pytest.raises(ValueError, match="seg"):
        cm.cost_map(np.zeros((4, 4, 3), np.uint8), "human")
    with pytest.raises(ValueError, match="embodiment"):
        cm.cost_map(np.zeros((4, 4), np.uint8), "tank")


def test_unknown_class_and_key_are_errors():
    raw = cm.derive_cost_config()
    raw["embodiments"]["human"]["free"].append("Lava")
    with pytest.raises(cm.CostConfigError, match="Lava"):
        cm.parse_cost_config(raw)
    raw = cm.derive_cost_config()
    raw["embodiments"]["legged"]["soft"]["Mud"] = 0.1
    with pytest.raises(cm.CostConfigError, match="Mud"):
        cm.parse_cost_config(raw)
    raw = cm.derive_cost_config()
    raw["params"]["cobs"] = 1.0
    with pytest.raises(cm.CostConfigError, match="cobs"):
        cm.parse_cost_config(raw)
    raw = cm.derive_cost_config()
    raw["embodiments"]["human"]["soft"]["Road"] = 0.9  # 0.9 + lambda_ext >= c_obs
    with pytest.raises(cm.CostConfigError, match="Road"):
        cm.parse_cost_config(raw)


def test_toml_roundtrip(tmp_path):
    d = cm.derive_cost_config(obstacle_min_penalty=500)
    p = tmp_path / "c.toml"
    p.write_text(cm.dump_cost_toml(d, "test"))
    cfg = cm.load_cost_config(p)
    assert "Bike Lane" not in {cm.CLASS_NAMES[i] for i, _ in cfg.get("human").soft}
    assert cfg.get("human").rho[cm.CLASS_ID["Road"]] == pytest.approx(0.4)


def _brute_inflated(seg, table, inflate, params):
    """Eqs. 8-12 by brute force after the clearance: pixels within r (pixel centres, r scaled like
    d_max) of a pixel of an inflated class are obstacles."""
    h, w = seg.shape
    scale = w / params.reference_width if params.reference_width else 1.0
    rr, cc = np.mgrid[:h, :w]
    near = np.zeros((h, w), bool)
    for cid, r in inflate:
        for y, x in zip(*np.nonzero(seg == cid)):
            near |= (rr - y) ** 2 + (cc - x) ** 2 <= (r * scale) ** 2
    obstacle = cm.NUM_CLASSES  # a class id in neither set
    seg2 = np.where(near, obstacle, seg)
    free, rho = table
    return _brute_cost(seg2, (set(free), rho), params)


@pytest.mark.parametrize("emb", EMBODIMENTS)
def test_cost_map_with_overrides_and_clearance_matches_bruteforce(emb):
    cfg = cm.load_cost_config()
    k = cfg.get(emb)
    classes = [cm.CLASS_ID[n] for n in ("Sidewalk", "Road", "Curb", "Person", "Snow", "Crosswalk - Plain")]
    seg = _blob_seg(21, 27, seed=10 + EMBODIMENTS.index(emb), classes=classes)
    want = _brute_inflated(seg, (set(k.free), k.rho), k.inflate, cfg.params)
    np.testing.assert_allclose(cm.cost_map(seg, emb, cfg), want, atol=1e-5)


def test_overrides_are_what_docs_costmaps_md_says():
    """The per-embodiment overrides (hand-written oracle of docs/costmaps.md, "Overrides")."""
    cfg = cm.load_cost_config()
    base = {e: cm.class_tables(e, cfg) for e in EMBODIMENTS}
    c_obs = cfg.params.c_obs
    cid = cm.CLASS_ID

    def cost(e, n):
        return float(base[e][0][cid[n]])

    for e in ("human", "legged", "wheeled"):  # pedestrians and sidewalk robots: road only at a crosswalk
        assert cost(e, "Road") == c_obs and cost(e, "Crosswalk - Plain") == 0.0
    assert cost("bicycle", "Road") == 0.0
    for e in ("wheeled", "bicycle"):  # wheels cannot climb curbs or steps; curb cuts are the way
        assert cost(e, "Curb") == c_obs and cost(e, "Curb Cut") == 0.0
    assert cost("human", "Curb") == pytest.approx(0.2) and cost("legged", "Curb") == 0.0
    assert cost("legged", "Sand") == 0.0 and cost("legged", "Snow") == 0.0 and cost("human", "Snow") == pytest.approx(0.15)
    assert cost("legged", "Terrain") == c_obs  # rough ground, not grass: NaviTrace's scorer gives it 800
    assert cost("human", "Person") == pytest.approx(0.2)
    for e in ("legged", "wheeled", "bicycle"):
        assert cost(e, "Person") == c_obs and dict(cfg.get(e).inflate)[cid["Person"]] > 0
    assert not dict(cfg.get("human").inflate)
    # legged is no longer a copy of human
    assert not np.array_equal(base["human"][0], base["legged"][0])


def test_clearance_closes_a_gap_for_robots_only():
    """Two people 6 px apart on a sidewalk at 128 px width: a person passes between, a robot does not."""
    seg = np.full((40, 128), cm.CLASS_ID["Sidewalk"], np.uint8)
    seg[18:22, 58:61] = cm.CLASS_ID["Person"]
    seg[18:22, 67:70] = cm.CLASS_ID["Person"]
    cfg = cm.load_cost_config()
    mid = (20, 64)
    assert cm.cost_map(seg, "human", cfg)[mid] < cfg.params.c_obs
    assert cm.cost_map(seg, "legged", cfg)[mid] >= cfg.params.c_obs


def test_override_errors_name_the_key():
    raw = cm.derive_cost_config()
    raw["overrides"] = {"legged": {"obstacle": ["Roadd"]}}
    with pytest.raises(cm.CostConfigError, match=r"overrides.legged\].obstacle"):
        cm.parse_cost_config(raw)
    raw["overrides"] = {"legged": {"free": ["Person"], "inflate": {"Person": 4.0}}}
    with pytest.raises(cm.CostConfigError, match="only an obstacle class"):
        cm.parse_cost_config(raw)
    raw["overrides"] = {"robot": {"obstacle": ["Road"]}}
    with pytest.raises(cm.CostConfigError, match="robot"):
        cm.parse_cost_config(raw)
    raw["overrides"] = {"human": {"obstacle": ["Road"], "free": ["Road"]}}
    with pytest.raises(cm.CostConfigError, match="twice"):
        cm.parse_cost_config(raw)
