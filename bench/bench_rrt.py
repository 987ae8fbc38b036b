"""CE-RRT* benchmark: path cost J and plans/s per core vs OMPL's RRTstar and the optimal grid planner.

Same cost maps (synthetic blob segmentations through data_pipeline.costmap, random embodiment), start
(bottom centre), goal (random traversable pixel in the upper half), steering range, goal bias and
iteration count for both planners; OMPL gets a state validity checker "C < C_obs", its motions checked
at points check_resolution (0.5 px) apart (ours are checked exactly, every pixel an edge passes
through), and an optimization objective with the same J (motion cost d(a, b) * w(b), eq. 13-14).
OMPL's RRTstar has no fixed-radius mode (its r-disc radius is capped at the range), so it runs with its
default k-nearest rewiring; ours uses the paper's fixed r = 60 px.

Reports (medians over plans that both planners solved):
  J ratio      ours / OMPL, ours / grid (J on the raw paths, eq. 13)
  J_dense      J of the paths densified to 1 px steps (comparable to the grid path, whose steps are 1 px)
  plans/s/core ours (lockstep batch in one process, one thread) vs OMPL (one plan at a time, from Python),
               from process CPU time (both are single-threaded), so other load on the machine does not
               distort it; ours' wall time is printed too. Ours: median over --repeat runs of the batch;
               OMPL: median over its problems
  touch        fraction of returned paths that meet an obstacle pixel: sampled every 0.02 px along each
               edge, and (ours) exactly (data_pipeline.rrt_edges.supercover_free)
  baseline     --baseline FILE runs another version of data_pipeline/rrt_star.py (e.g. from
               `git show REV:data_pipeline/rrt_star.py > FILE`) on the same problems in the same run

Runs on any machine with NumPy (the planner is CPU code; no accelerator is used):
  python bench/bench_rrt.py --sizes 64 256 --num 64 --ompl-num 8
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from data_pipeline import costmap as cm  # noqa: E402
from data_pipeline import rrt_edges as edges  # noqa: E402
from data_pipeline import rrt_star as rs  # noqa: E402
from data_pipeline.grid_planner import grid_plan  # noqa: E402

CLASSES = ["Sidewalk", "Road", "Terrain", "Building", "Car", "Curb", "Sand", "Pole", "Vegetation", "Bike Lane"]


def blob_seg(size: int, seed: int) -> np.ndarray:
    """A street-like random segmentation: sidewalk/road halves, then random discs and boxes of classes."""
    rng = np.random.default_rng([seed, 0])
    seg = np.full((size, size), cm.CLASS_ID["Sidewalk"], np.uint8)
    seg[:, int(size * rng.uniform(0.3, 0.7)):] = cm.CLASS_ID["Road"]
    rr, cc = np.mgrid[:size, :size]
    for _ in range(rng.integers(6, 14)):
        c = cm.CLASS_ID[CLASSES[rng.integers(len(CLASSES))]]
        r0, c0 = rng.uniform(0, size, 2)
        rad = rng.uniform(0.03, 0.12) * size
        if rng.random() < 0.5:
            seg[(rr - r0) ** 2 + (cc - c0) ** 2 < rad**2] = c
        else:
            seg[(np.abs(rr - r0) < rad) & (np.abs(cc - c0) < rad * rng.uniform(0.3, 2))] = c
    return seg


def make_problems(size: int, num: int, seed: int, cfg: rs.RRTConfig):
    maps, starts, goals = [], [], []
    i = 0
    while len(maps) < num:
        rng = np.random.default_rng([seed, size, i])
        c = cm.cost_map(blob_seg(size, seed * 100003 + size * 1000 + i), int(rng.integers(4)))
        i += 1
        s = np.array([size / 2, size - 0.5])
        free = np.argwhere(c[: size // 2] < cfg.c_obs)
        if len(free) == 0:
            continue
        r, col = free[rng.integers(len(free))]
        g = np.array([col + 0.5, r + 0.5])
        if grid_plan(c, s, g, config=cfg).trace is None:  # keep problems with a solution
            continue
        maps.append(c)
        starts.append(s)
        goals.append(g)
    return np.stack(maps), np.stack(starts), np.stack(goals)


def ompl_plan(cost, start, goal, cfg: rs.RRTConfig):
    """OMPL RRTstar with the same J, validity, range, goal bias and iteration count. (path | None, seconds)."""
    from ompl import base as ob
    from ompl import geometric as og

    h, w = cost.shape
    eta, c_max, c_obs = cfg.eta, cfg.c_max, cfg.c_obs
    cl = cost.tolist()  # Python lists: faster scalar reads in the callbacks

    space = ob.RealVectorStateSpace(2)
    bounds = ob.RealVectorBounds(2)
    bounds.setLow(0, 0.0)
    bounds.setHigh(0, w - 1e-6)
    bounds.setLow(1, 0.0)
    bounds.setHigh(1, h - 1e-6)
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)
    si.setStateValidityChecker(lambda s: cl[int(s[1])][int(s[0])] < c_obs)
    si.setStateValidityCheckingResolution(cfg.check_resolution / space.getMaximumExtent())
    si.setup()

    class Objective(ob.OptimizationObjective):
        def stateCost(self, s):
            return ob.Cost(0.0)

        def motionCost(self, a, b):
            bx, by = b[0], b[1]
            d = ((a[0] - bx) ** 2 + (a[1] - by) ** 2) ** 0.5
            return ob.Cost(d * (1.0 + eta * cl[int(by)][int(bx)] / c_max))

    pdef = ob.ProblemDefinition(si)
    st, gl = space.allocState(), space.allocState()
    st[0], st[1] = float(start[0]), float(start[1])
    gl[0], gl[1] = float(goal[0]), float(goal[1])
    pdef.setStartAndGoalStates(st, gl, 1e-6)
    obj = Objective(si)
    pdef.setOptimizationObjective(obj)
    pl = og.RRTstar(si)
    pl.setRange(cfg.step)
    pl.setGoalBias(cfg.p_goal)
    pl.setProblemDefinition(pdef)
    pl.setup()
    n = cfg.iterations
    t0 = time.process_time()
    status = pl.solve(ob.PlannerTerminationCondition(lambda: pl.numIterations() >= n))
    dt = time.process_time() - t0
    if "Exact" not in str(status):
        return None, dt
    p = pdef.getSolutionPath()
    return np.array([[p.getState(i)[0], p.getState(i)[1]] for i in range(p.getStateCount())]), dt


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 256])
    ap.add_argument("--num", type=int, default=32, help="problems per size for our planner and the grid")
    ap.add_argument("--ompl-num", type=int, default=8, help="of those, how many also go to OMPL (slow)")
    ap.add_argument("--batch", type=int, default=128, help="lockstep batch size of our planner")
    ap.add_argument("--iterations", type=int, default=rs.PAPER.iterations)
    ap.add_argument("--preset", choices=sorted(rs.PRESETS), default="paper")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("--compare-fast", action="store_true", help="also run the 'fast' preset on the same problems")
    ap.add_argument("--repeat", type=int, default=1, help="time our planner (and the baseline, interleaved) over this many runs (median)")
    ap.add_argument("--baseline", default=None, help="another rrt_star.py to run on the same problems")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    cfg = rs.config_from_costs(base=dataclasses.replace(rs.PRESETS[args.preset], iterations=args.iterations))
    try:
        import ompl  # noqa: F401

        have_ompl = True
    except ImportError:
        have_ompl = False
        print("ompl not importable (pip install ompl); OMPL columns skipped", file=sys.stderr)
    if have_ompl:
        from ompl import util as ou

        ou.setLogLevel(ou.LogLevel.LOG_ERROR)
    out = {"device": platform.processor() or platform.machine(), "cpu": _cpu_name(), "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
           "config": dataclasses.asdict(cfg), "sizes": {}}
    print(f"# CE-RRT* benchmark  {out['cpu']}  {out['date']}")
    print(f"# iterations={cfg.iterations} step={cfg.step} radius={cfg.radius} p_goal={cfg.p_goal} eta={cfg.eta}")
    out["loadavg_start"] = os.getloadavg()  # other load on the machine (CPU times are inflated under it)
    for size in args.sizes:
        maps, starts, goals = make_problems(size, args.num, args.seed, cfg)
        seeds = [[args.seed, size, i] for i in range(len(maps))]
        base_rs = _load(args.baseline) if args.baseline else None
        t_ours, t_b, cpu_o, cpu_b = [], [], [], []
        for r in range(max(1, args.repeat)):  # with a baseline: interleaved, alternating which goes first
            for mod in ((rs, base_rs) if r % 2 == 0 else (base_rs, rs)):
                if mod is None:
                    continue
                t, wall, res_ = _timed(mod, maps, starts, goals, seeds, cfg, args.batch, 1)
                if mod is rs:
                    cpu_o.append(t)
                    wall_ours, ours = wall, res_
                else:
                    cpu_b.append(t)
                    bres = res_
        t_ours = float(np.median(cpu_o))
        grid = [grid_plan(maps[i], starts[i], goals[i], config=cfg) for i in range(len(maps))]
        dense = lambda p, i: rs.path_cost(rs.densify(p, 1.0), maps[i], eta=cfg.eta, c_max=cfg.c_max)  # noqa: E731
        r_grid = [ours[i].cost / grid[i].cost for i in range(len(maps)) if ours[i].ok]
        r_grid_dense = [dense(ours[i].path, i) / grid[i].cost for i in range(len(maps)) if ours[i].ok]
        res = {"num": len(maps), "ours_solved": sum(r.ok for r in ours), "ours_cpu_s_per_plan": t_ours,
               "ours_wall_s_per_plan": wall_ours, "ours_plans_per_cpu_s": 1 / t_ours, "J_ours_over_grid_median": float(np.median(r_grid)),
               "Jdense_ours_over_grid_median": float(np.median(r_grid_dense)),
               "ours_iterations_median": float(np.median([r.iterations for r in ours])),
               "ours_touch_0.02px": _touch_frac([r.path for r in ours if r.ok], maps[[r.ok for r in ours]], cfg),
               "ours_touch_exact": _touch_frac([r.path for r in ours if r.ok], maps[[r.ok for r in ours]], cfg, True)}
        if args.repeat > 1:
            res["ours_cpu_s_per_plan_runs"] = [round(v, 4) for v in cpu_o]
        if base_rs is not None:
            t_b = float(np.median(cpu_b))
            if args.repeat > 1:
                res["baseline_cpu_s_per_plan_runs"] = [round(v, 4) for v in cpu_b]
            same = sum(a.ok == b.ok and np.array_equal(a.path, b.path) for a, b in zip(ours, bres))
            rb = [ours[i].cost / bres[i].cost for i in range(len(maps)) if ours[i].ok and bres[i].ok]
            res.update({"baseline_cpu_s_per_plan": t_b, "speedup_vs_baseline": t_b / t_ours,
                        "baseline_same_plans": same, "J_ours_over_baseline_median": float(np.median(rb)),
                        "baseline_touch_0.02px": _touch_frac([r.path for r in bres if r.ok], maps[[r.ok for r in bres]], cfg)})
        if args.compare_fast:
            fast = rs.config_from_costs(base=rs.FAST)
            t0 = time.process_time()
            fr = []
            for b0 in range(0, len(maps), args.batch):
                sl = slice(b0, b0 + args.batch)
                fr += rs.plan_batch(maps[sl], starts[sl], goals[sl], seeds=seeds[sl], config=fast)
            t_fast = (time.process_time() - t0) / len(maps)
            rf = [fr[i].cost / ours[i].cost for i in range(len(maps)) if fr[i].ok and ours[i].ok]
            res.update({"fast_cpu_s_per_plan": t_fast, "fast_speedup_vs_paper": t_ours / t_fast,
                        "J_fast_over_paper_median": float(np.median(rf)), "fast_solved": sum(r.ok for r in fr)})
        if have_ompl and args.ompl_num:
            t_om, r_om, r_om_dense, om_grid, om_solved, om_paths = [], [], [], [], 0, []
            for i in range(min(args.ompl_num, len(maps))):
                p, dt = ompl_plan(maps[i], starts[i], goals[i], cfg)
                t_om.append(dt)
                if p is None:
                    continue
                om_solved += 1
                om_paths.append((p, i))
                j_om = rs.path_cost(p, maps[i], eta=cfg.eta, c_max=cfg.c_max)
                om_grid.append(j_om / grid[i].cost)
                if ours[i].ok:
                    r_om.append(ours[i].cost / j_om)
                    r_om_dense.append(dense(ours[i].path, i) / dense(p, i))
            t_o = float(np.median(t_om))
            res.update({"ompl_num": len(t_om), "ompl_solved": om_solved, "ompl_cpu_s_per_plan_median": t_o,
                        "ompl_plans_per_cpu_s": 1 / t_o, "speedup_plans_per_cpu_s": t_o / t_ours,
                        "J_ours_over_ompl_median": float(np.median(r_om)) if r_om else None,
                        "Jdense_ours_over_ompl_median": float(np.median(r_om_dense)) if r_om_dense else None,
                        "J_ompl_over_grid_median": float(np.median(om_grid)) if om_grid else None,
                        "ompl_touch_0.02px": _touch_frac([p for p, _ in om_paths], maps[[i for _, i in om_paths]], cfg)})
        res["loadavg_after"] = os.getloadavg()
        out["sizes"][str(size)] = res
        print(f"\n## {size}x{size}  ({res['num']} problems, ours solved {res['ours_solved']})")
        for k, v in res.items():
            print(f"  {k:32s} {v:.4g}" if isinstance(v, float) else f"  {k:32s} {v}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)  # skip interpreter teardown: OMPL's nanobind bindings print leak reports at exit


def _timed(mod, maps, starts, goals, seeds, cfg, batch, repeat):
    """(median CPU s per plan over `repeat` runs, wall s per plan of the last, plans) for mod.plan_batch."""
    cpu = []
    for _ in range(max(1, repeat)):
        t0, w0 = time.process_time(), time.perf_counter()
        out = []
        for b0 in range(0, len(maps), batch):
            sl = slice(b0, b0 + batch)
            out += mod.plan_batch(maps[sl], starts[sl], goals[sl], seeds=seeds[sl], config=cfg)
        cpu.append((time.process_time() - t0) / len(maps))
        wall = (time.perf_counter() - w0) / len(maps)
    return float(np.median(cpu)), wall, out


def _touch_frac(paths, maps, cfg, exact=False):
    """Fraction of the paths with an edge that meets a pixel C >= C_obs: points every 0.02 px along each edge
    (exact=False) or the exact supercover check."""
    if not paths:
        return None
    bad = 0
    for p, c in zip(paths, maps):
        blk = c >= cfg.c_obs
        if exact:
            p32 = np.asarray(p, np.float32)
            n = len(p32) - 1
            f = edges.supercover_free(edges.cover_tables(blk[None]), c.shape[1], c.shape[0], np.zeros(n, np.int64),
                                    p32[:-1, 0], p32[:-1, 1], p32[1:, 0], p32[1:, 1])
            bad += not f.all()
        else:
            bad += bool(blk[tuple(np.floor(rs.densify(p, 0.02)[:, ::-1]).astype(int).T)].any())
    return bad / len(paths)


def _load(path):
    import importlib.util

    spec = importlib.util.spec_from_file_location("rrt_star_baseline", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def _cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


if __name__ == "__main__":
    raise SystemExit(main())
