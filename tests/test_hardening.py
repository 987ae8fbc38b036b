"""Issue 30, hardening round 2: one test (or a few) per row of the issue's table, each failing on a1c7c19.

Rows: (1) special files read without a bound, (2) writers replacing non-regular targets, (3) one greedy
client starving the server, (4) a shard folder linked out of its dataset, (5) two writers on one run or
dataset, (6) restore casting dtypes / ignoring the step, (7) exceptions leaking through the CLI boundary,
(8) unbounded sizes, (9) an unsealed dataset manifest, (10) model.json fields not cross-checked against its
config, (11) stale temporary files. Cases that could hang or exhaust memory on a broken implementation run
in a subprocess under a 4 GiB address-space limit and a 60 s timeout; everything is loopback and bounded.
"""

from __future__ import annotations

import json
import os
import socket
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import make_tiny_cfg
from ctjax import checkpoint
from ctjax.checkpoint import IntegrityError
from ctjax.cli import main
from ctjax.config import ConfigError, load_config
from ctjax.deploy import export
from ctjax.deploy import serve as SV
from ctjax.deploy.client import CrossTracerClient
from data_pipeline import dataset as D

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "experiments" / "paper.toml"
TINY_BACKBONE = "random:vocab_size=30522,hidden=32,layers=1,heads=2,intermediate=64,max_position=64"
N, SHARD, RES, TRAIN_RES = 6, 3, 32, 64
AS_LIMIT = 4 << 30
RUNNER = r"""
import resource, signal, sys
resource.setrlimit(resource.RLIMIT_AS, (%d, %d))
fsize = int(sys.argv[1])
if fsize:
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))
from ctjax.cli import main
sys.exit(main(sys.argv[2:]))
""" % (AS_LIMIT, AS_LIMIT)


def _cli(args, *, timeout: float = 60, fsize: int = 0):
    """`ctjax ARGS` in a subprocess under a 4 GiB address-space limit: (exit status or None on timeout,
    stderr, seconds)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    t0 = time.monotonic()
    try:
        p = subprocess.run([sys.executable, "-c", RUNNER, str(fsize), *map(str, args)], capture_output=True,
                           text=True, timeout=timeout, env=env, cwd=ROOT)
    except subprocess.TimeoutExpired:
        return None, "", time.monotonic() - t0
    return p.returncode, p.stderr, time.monotonic() - t0


def _one_line(stderr: str, verb: str) -> str:
    lines = [ln for ln in stderr.splitlines() if ln.startswith("ctjax ")]
    assert "Traceback" not in stderr, stderr[-2000:]
    assert len(lines) == 1 and lines[0].startswith(f"ctjax {verb}: error: "), stderr[-2000:]
    return lines[0]


def _run(argv, capsys):
    """(exit status, last stderr line) of ``ctjax.cli.main`` in this process; an exception that escapes
    the boundary gives status "raised"."""
    try:
        rc = main([str(a) for a in argv])
    except BaseException as e:  # noqa: BLE001 - what the old boundary let through
        return "raised", f"{type(e).__name__}: {e}"
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return rc, (err.strip().splitlines() or [""])[-1]


# ---------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def straight_model(tmp_path_factory):
    cfg = make_tiny_cfg(**{"proposer.kind": "straight"})
    m = export.random_model(cfg, 1)
    d = tmp_path_factory.mktemp("straight")
    export.save_model(d, cfg, m.adapter_params)
    return d, m


@pytest.fixture(scope="module")
def vl_model(tmp_path_factory):
    cfg = make_tiny_cfg(**{"tracer.backbone": TINY_BACKBONE, "tracer.max_text_len": 8})
    m = export.random_model(cfg, 3, proposer="vl_tracer")
    d = tmp_path_factory.mktemp("vl")
    export.save_model(d, cfg, m.adapter_params, m.tracer_params)
    return d, m


@pytest.fixture(scope="module")
def png(tmp_path_factory):
    p = tmp_path_factory.mktemp("img") / "x.png"
    cv2.imwrite(str(p), (np.random.default_rng(0).random((40, 48, 3)) * 255).astype(np.uint8))
    return p


def _copy_model(src: Path, dst: Path) -> Path:
    dst.mkdir()
    for f in src.iterdir():
        (dst / f.name).write_bytes(f.read_bytes())
    return dst


def _reseal(mj: Path, edit) -> None:
    meta = json.loads(mj.read_text())
    edit(meta)
    mj.write_text(json.dumps(checkpoint.seal(meta), indent=1))


def _write_dataset(root: Path, *, rgb_dtype=np.uint8, nan_goal: bool = False) -> Path:
    """A tiny valid dataset through the real writer (manifest, 2 shards, no labels)."""
    rng = np.random.default_rng(0)
    root.mkdir(parents=True)
    D.write_manifest(root, {"schema": D.SCHEMA, "num_samples": N, "shard_size": SHARD, "resolution": RES,
                            "train_resolution": TRAIN_RES, "generator": {"synthetic": True},
                            "splits": {"train": [0, 1, 2, 3], "val": [4], "test": [5]}, "shards": [],
                            "layer_fields": {}})
    for k in range(N // SHARD):
        goal = rng.uniform(2, RES - 2, (SHARD, 2)).astype(np.float32)
        if nan_goal:
            goal[1, 0] = np.nan
        base = {"rgb": rng.integers(0, 255, (SHARD, RES, RES, 3)).astype(rgb_dtype),
                "rgb64": rng.integers(0, 255, (SHARD, TRAIN_RES, TRAIN_RES, 3), dtype=np.uint8),
                "seg": np.full((SHARD, RES, RES), 2, np.uint8), "depth": np.ones((SHARD, RES, RES), np.float32),
                "start_px": np.tile([RES / 2, RES - 1.0], (SHARD, 1)).astype(np.float32), "goal_px": goal,
                "index": np.arange(k * SHARD, (k + 1) * SHARD, dtype=np.int64)}
        meta = [{"index": int(i), "instruction": "go to the bench", "split": "train", "categories": [],
                 "layout": "street"} for i in base["index"]]
        D.add_shard_to_manifest(root, D.write_shard(root, k, base, meta))
    return root


LABEL = ["--preset", "fast", "--iterations", "50", "--workers", "1", "--no-progress"]


# ------------------------------------------------------------- row 1: /dev/zero and FIFOs, bounded reads
@pytest.mark.parametrize("case", ["predict_devzero", "export_fifo"])
def test_special_weight_files_end_in_one_line_under_4gb(case, straight_model, png, tmp_path):
    """adapter.safetensors linked to /dev/zero (predict) or replaced by a FIFO (export): under a 4 GiB
    address-space limit the command ends within 60 s with exit 2 and one line naming the file."""
    d = _copy_model(straight_model[0], tmp_path / "m")
    (d / "adapter.safetensors").unlink()
    if case == "predict_devzero":
        os.symlink("/dev/zero", d / "adapter.safetensors")
        args, verb = ["predict", d, "--image", png, "--goal", 10, 20], "predict"
    else:
        os.mkfifo(d / "adapter.safetensors")
        args, verb = ["export", d, "--format", "safetensors", "--out", tmp_path / "out"], "export"
    rc, err, secs = _cli(args)
    assert rc == 2 and secs <= 60, (rc, secs, err[-1500:])
    line = _one_line(err, verb)
    assert "adapter.safetensors" in line


def test_checkpoint_fifo_is_refused_not_waited_for(tmp_path):
    """A checkpoint whose tensors file is a FIFO: ``restore`` (train's resume) raises IntegrityError at once."""
    tree = {"w": np.arange(4, dtype=np.float32), "step": np.asarray(3, np.int32)}
    checkpoint.save(tmp_path, 3, tree)
    st = tmp_path / "step_00000003.safetensors"
    st.unlink()
    os.mkfifo(st)
    code = ("import sys, numpy as np, resource\n"
            f"resource.setrlimit(resource.RLIMIT_AS, ({AS_LIMIT}, {AS_LIMIT}))\n"
            "from ctjax import checkpoint\n"
            "try:\n"
            f"    checkpoint.restore({str(tmp_path)!r}, {{'w': np.zeros(4, np.float32), 'step': np.int32(0)}})\n"
            "except checkpoint.IntegrityError as e:\n"
            "    print(e); sys.exit(2)\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       env={**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"})
    assert p.returncode == 2 and "step_00000003.safetensors" in p.stdout and "FIFO" in p.stdout, p.stdout + p.stderr


# ------------------------------------------------------------------ row 2: --json over a device or FIFO
def test_json_output_never_replaces_a_special_file(straight_model, png, tmp_path, capsys):
    fifo = tmp_path / "out.fifo"
    os.mkfifo(fifo)
    targets = [fifo]
    dev = tmp_path / "mynull"
    try:  # a private character device (1, 3) = null; never the system's /dev nodes
        os.mknod(dev, stat.S_IFCHR | 0o666, os.makedev(1, 3))
        targets.append(dev)
    except (PermissionError, OSError):
        pass
    for t in targets:
        kind = stat.S_IFMT(os.stat(t).st_mode)
        rc, line = _run(["predict", straight_model[0], "--image", png, "--goal", 10, 20, "--json", t], capsys)
        assert rc == 2 and "--json" in line and str(t) in line, (t, rc, line)
        assert stat.S_IFMT(os.stat(t).st_mode) == kind  # still a FIFO / still a character device
    ok = tmp_path / "ok.json"
    rc, _ = _run(["predict", straight_model[0], "--image", png, "--goal", 10, 20, "--json", ok], capsys)
    assert rc == 0 and json.loads(ok.read_text())["predictions"]
    assert not list(tmp_path.glob(".*.tmp"))


def test_checkpoint_save_refuses_a_fifo_target(tmp_path):
    os.mkfifo(tmp_path / "step_00000001.json")
    with pytest.raises(ValueError, match="FIFO"):
        checkpoint.save(tmp_path, 1, {"w": np.ones(2, np.float32)})
    assert stat.S_ISFIFO(os.stat(tmp_path / "step_00000001.json").st_mode)


def test_a_fifo_in_a_run_directory_is_refused_not_opened(tmp_path, capsys):
    """RUN/metrics.jsonl as a FIFO (opening it to append would block for ever): one line, exit 2, first."""
    run = tmp_path / "run"
    run.mkdir()
    os.mkfifo(run / "metrics.jsonl")
    rc, line = _run(["train", PAPER, "--data", tmp_path / "nowhere", "--out", run], capsys)
    assert rc == 2 and "metrics.jsonl" in line and "FIFO" in line, (rc, line)


# ------------------------------------------------------------------- row 3: one client holding 40 sockets
def _fairness(model, seconds: float) -> tuple[int, int, dict]:
    """A client at 127.0.0.2 keeps 40 connections that send half a request line and stall (reopened as
    soon as the server answers or closes them); another at 127.0.0.1 probes /healthz every 50 ms.
    Returns (probes answered 200, probes, the server's connection stats)."""
    ok = n = 0
    with SV.CrossTracerServer(model, "127.0.0.1", 0, warmup=False, header_timeout_s=2.0) as srv:
        stop = threading.Event()

        def greedy():
            socks: list[socket.socket] = []
            while not stop.is_set():
                while len(socks) < 40 and not stop.is_set():
                    s = socket.socket()
                    try:
                        s.settimeout(1.0)
                        s.bind(("127.0.0.2", 0))
                        s.connect(("127.0.0.1", srv.port))
                        s.sendall(b"GET /healthz HTTP/1.1\r\n")
                        s.setblocking(False)
                        socks.append(s)
                    except OSError:
                        s.close()
                        break
                for s in list(socks):
                    try:
                        s.recv(65536)  # an answer (503, 408) or the close: reopen it
                    except BlockingIOError:
                        continue
                    except OSError:
                        pass
                    s.close()
                    socks.remove(s)
                time.sleep(0.01)
            for s in socks:
                s.close()

        t = threading.Thread(target=greedy, daemon=True)
        t.start()
        time.sleep(0.5)  # let it take what it can
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            n += 1
            try:
                ok += CrossTracerClient(srv.url, timeout=2.0).health()["status"] == "ok"
            except Exception:  # noqa: BLE001 - a 503 or a timeout is a failed probe
                pass
            time.sleep(0.05)
        stop.set()
        t.join(timeout=10)
        stats = dict(srv.httpd.stats)
    return ok, n, stats


def test_one_greedy_client_does_not_starve_another(straight_model):
    ok, n, stats = _fairness(straight_model[1], 5.0)
    assert n >= 20 and ok / n >= 0.9, (ok, n, stats)
    assert stats["refused_per_client"] > 0  # the greedy client was held at its cap


def test_a_stalled_connection_gives_its_slot_to_a_new_client(straight_model):
    """Every slot held by one peer's stalled requests (max_connections = 4, no reserve at that size): a new
    peer's request is served at once, the greedy peer's longest-stalled connection is closed for it."""
    with SV.CrossTracerServer(straight_model[1], "127.0.0.1", 0, warmup=False, header_timeout_s=10.0,
                              max_connections=4) as srv:
        held = []
        try:
            for _ in range(4):
                s = socket.socket()
                s.settimeout(5.0)
                s.bind(("127.0.0.2", 0))
                s.connect(("127.0.0.1", srv.port))
                s.sendall(b"GET /healthz HTTP/1.1\r\n")
                held.append(s)
                time.sleep(0.05)
            time.sleep(0.3)
            t0 = time.monotonic()
            assert CrossTracerClient(srv.url, timeout=5.0).health()["status"] == "ok"
            assert time.monotonic() - t0 < 3.0  # not after the 10 s header deadline
            assert srv.httpd.stats["reclaimed"] == 1
            assert held[0].recv(65536) == b""  # the longest-stalled one was closed, unanswered
        finally:
            for s in held:
                s.close()


@pytest.mark.slow
def test_one_greedy_client_for_20_seconds(straight_model):
    ok, n, stats = _fairness(straight_model[1], 20.0)
    assert n >= 100 and ok / n >= 0.9, (ok, n, stats)


# ------------------------------------------------------------ row 4: a shard folder linked out of the data
def test_shard_symlinked_out_of_the_dataset_is_refused(tmp_path, capsys):
    root = _write_dataset(tmp_path / "data")
    elsewhere = tmp_path / "elsewhere"
    (root / "shard-00001").rename(elsewhere)
    os.symlink(elsewhere, root / "shard-00001")
    with pytest.raises(D.DatasetError, match="outside"):
        D.open(root)
    rc, line = _run(["label", "--data", root, "--force", *LABEL], capsys)
    assert rc == 2 and "shard-00001" in line and "outside" in line, (rc, line)
    assert not (elsewhere / "labels.npz").exists() and not list(elsewhere.glob(".labels*"))


# --------------------------------------------------------------- row 5: one writer per run and per dataset
HOLDER = r"""
import sys, time
import {module} as M
def hold(*a, **k):
    print("holding", flush=True)
    time.sleep(30)
    return {{}}
M.{attr} = hold
from ctjax.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.parametrize("verb", ["train", "label", "export"])
def test_second_writer_exits_2_naming_the_first(verb, straight_model, tmp_path, capsys, monkeypatch):
    """A first `ctjax VERB` holds its run / dataset / output directory (its work stubbed by a sleep); a
    second one on the same directory exits 2 naming the first one's PID (before doing any work)."""
    data = _write_dataset(tmp_path / "data")
    out = tmp_path / "out"
    if verb == "train":
        module, attr = "ctjax.training.stages", "run_stage2"
        args = ["train", PAPER, "--data", data, "--out", out]
    elif verb == "label":
        module, attr = "data_pipeline.dataset", "open"
        args = ["label", "--data", data, *LABEL]
    else:
        module, attr = "ctjax.deploy.export", "load_model"
        args = ["export", straight_model[0], "--format", "safetensors", "--out", out]
    first = subprocess.Popen([sys.executable, "-c", HOLDER.format(module=module, attr=attr), *map(str, args)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                             env={**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"})
    try:
        for _ in range(100):  # libraries may print a line or two first
            line = first.stdout.readline()
            if not line or line.strip() == "holding":
                break
        assert line.strip() == "holding", first.stderr.read()[-2000:]
        if verb == "train":  # the second trainer's work is stubbed too: only the lock may stop it
            monkeypatch.setattr("ctjax.training.stages.run_stage2", lambda *a, **k: {"stub": True})
        rc, line = _run(args, capsys)
        assert rc == 2 and f"PID {first.pid}" in line, (rc, line)
    finally:
        first.kill()
        first.wait(timeout=30)
    if verb == "train":  # the lock goes with its holder (killed): the next trainer gets in
        rc, _ = _run(args, capsys)
        assert rc == 0


@pytest.mark.slow
def test_two_real_trainers_on_one_out(tmp_path):
    """The issue's case without stubs: two `ctjax train --out R` started together; one exits 2 naming the
    other's PID, the other trains to the end, and metrics.jsonl holds every record once."""
    from test_cli_errors import _write_dataset as write_labeled

    data = write_labeled(tmp_path / "data")
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'base = "{PAPER}"\n[proposer]\nkind = "straight"\n[train]\nlog_every = 1\nchunk_steps = 2\n')
    run = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    args = [sys.executable, "-c", "import sys; from ctjax.cli import main; sys.exit(main())", "train", str(cfg),
            "--data", str(data), "--out", str(run), "--steps", "4", "--no-progress"]
    procs = [subprocess.Popen(args, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    try:
        outs = [p.communicate(timeout=540) for p in procs]
    finally:
        for p in procs:
            p.kill()
    codes = sorted(p.returncode for p in procs)
    assert codes == [0, 2], (codes, [o[1][-1500:] for o in outs])
    loser = next(i for i, p in enumerate(procs) if p.returncode == 2)
    winner = procs[1 - loser]
    assert f"PID {winner.pid}" in outs[loser][1].strip().splitlines()[-1]
    steps = [json.loads(ln).get("step") for ln in (run / "metrics.jsonl").read_text().splitlines()]
    train_steps = [json.loads(ln)["step"] for ln in (run / "metrics.jsonl").read_text().splitlines()
                   if not any(k.startswith("val_") for k in json.loads(ln))]
    assert steps and len(train_steps) == len(set(train_steps)), steps


# ------------------------------------------------------------------ row 6: restore checks dtype and step
def test_restore_refuses_other_dtypes_and_a_step_tensor_that_disagrees(tmp_path):
    template = {"w": np.zeros((3, 2), np.float32), "step": np.int32(0)}
    checkpoint.save(tmp_path / "a", 7, {"w": np.ones((3, 2), np.float16), "step": np.asarray(7, np.int32)})
    with pytest.raises(IntegrityError, match=r"w: expected float32, got float16"):
        checkpoint.restore(tmp_path / "a", template)
    checkpoint.save(tmp_path / "b", 7, {"w": np.ones((3, 2), np.int32), "step": np.asarray(7, np.int32)})
    with pytest.raises(IntegrityError, match=r"expected float32, got int32"):
        checkpoint.restore(tmp_path / "b", template)
    checkpoint.save(tmp_path / "c", 5, {"w": np.ones((3, 2), np.float32), "step": np.asarray(1000, np.int32)})
    with pytest.raises(IntegrityError, match=r"step tensor says 1000, the manifest step 5"):
        checkpoint.restore(tmp_path / "c", template)
    checkpoint.save(tmp_path / "d", 5, {"w": np.full((3, 2), 2.5, np.float32), "step": np.asarray(5, np.int32)})
    tree, meta = checkpoint.restore(tmp_path / "d", template)
    assert meta["step"] == 5 and int(tree["step"]) == 5 and np.array_equal(np.asarray(tree["w"]), np.full((3, 2), 2.5))
    assert np.asarray(tree["w"]).dtype == np.float32


# ------------------------------------------------------------------------- row 7: the CLI boundary
def test_serve_environment_and_address_errors_are_one_line(straight_model, capsys):
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    try:
        rc, line = _run(["serve", straight_model[0], "--port", busy.getsockname()[1], "--no-warmup"], capsys)
        assert rc == 1 and "in use" in line, (rc, line)  # the environment, not the input: exit 1
    finally:
        busy.close()
    rc, line = _run(["serve", straight_model[0], "--port", 99999, "--no-warmup"], capsys)
    assert rc == 2 and "--port" in line and "0..65535" in line, (rc, line)
    rc, line = _run(["serve", straight_model[0], "--host", "no-such-host.invalid", "--port", 0, "--no-warmup"], capsys)
    assert rc == 2 and "host" in line, (rc, line)


def test_file_too_large_during_a_save_is_one_line_exit_1(straight_model, tmp_path):
    out = tmp_path / "out"
    rc, err, _ = _cli(["export", straight_model[0], "--format", "safetensors", "--out", out], fsize=16 << 10)
    assert rc == 1, (rc, err[-2000:])
    line = _one_line(err, "export")
    assert "too large" in line.lower()
    assert not list(out.glob("*.safetensors")) and not list(out.glob(".*.tmp"))  # nothing partial left


def test_non_utf8_instruction_and_deep_toml_are_one_line(vl_model, png, tmp_path, capsys):
    rc, line = _run(["predict", vl_model[0], "--image", png, "--instruction", "go \udcff there"], capsys)
    assert rc == 2 and "instruction" in line and "UTF-8" in line, (rc, line)
    from ctjax.deploy import predict as P

    with pytest.raises(ValueError, match="instruction: not valid UTF-8"):  # the library refuses it too
        P.predict_files(vl_model[0], [png], "go \ud800 there", None)
    deep = tmp_path / "deep.toml"
    deep.write_text("x = " + "[" * 5000 + "]" * 5000 + "\n")
    rc, line = _run(["train", deep, "--data", tmp_path, "--out", tmp_path / "r"], capsys)
    assert rc == 2 and "deep.toml" in line, (rc, line)


def test_sizes_that_aborted_xla_are_refused_by_name(tmp_path, capsys):
    cfg = tmp_path / "w.toml"
    cfg.write_text(f'base = "{PAPER}"\n[data]\nnum_waypoints = 100000000\n')
    with pytest.raises(ConfigError, match="data.num_waypoints"):
        load_config(cfg)
    # --layouts is checked by the old code before rendering, so a missed bound names --layouts instead
    rc, line = _run(["generate", "--num", 1, "--out", tmp_path / "g", "--resolution", 100000, "--layouts", "x"], capsys)
    assert rc == 2 and "--resolution" in line, (rc, line)


# ---------------------------------------------------------------------------------- row 8: upper bounds
@pytest.mark.parametrize("argv,flag", [
    (lambda t: ["train", PAPER, "--data", t / "nowhere", "--out", t / "r", "--steps", 10**20], "--steps"),
    (lambda t: ["label", "--data", t / "nowhere", "--iterations", 10**12], "--iterations"),
    (lambda t: ["generate", "--num", 10**12, "--out", t / "g", "--resolution", 4], "--num"),
    (lambda t: ["serve", t / "nowhere", "--max-image-side", -1], "--max-image-side"),
])
def test_sizes_have_upper_bounds(argv, flag, tmp_path, capsys):
    """Each bound is checked first (the other arguments are bad too, so a missing bound shows as an error
    about something else, never as a run that does not end)."""
    rc, line = _run(argv(tmp_path), capsys)
    assert rc == 2 and flag in line, (rc, line)


# ------------------------------------------------------------------- row 9: the dataset manifest's seal
def test_dataset_manifest_edits_and_bad_arrays_are_refused(tmp_path, capsys):
    root = _write_dataset(tmp_path / "d")
    assert len(D.open(root)) == N
    m = json.loads((root / D.MANIFEST).read_text())
    m["splits"]["train"] = [0, 1, 2, 3, 5]
    m["splits"]["test"] = []
    (root / D.MANIFEST).write_text(json.dumps(m))  # still a valid manifest, but not the one written
    with pytest.raises(D.DatasetError, match="manifest_sha256"):
        D.open(root)
    for kw, match in (({"rgb_dtype": np.int64}, "'rgb' has dtype int64"), ({"nan_goal": True}, "'goal_px' contains NaN")):
        bad = _write_dataset(tmp_path / str(len(list(tmp_path.iterdir()))), **kw)  # consistent checksums
        with pytest.raises(D.DatasetError, match=match):
            D.open(bad)[0]


def test_garbage_meta_json_is_refused_by_label(tmp_path, capsys):
    root = _write_dataset(tmp_path / "d")
    d = root / "shard-00000"
    (d / "meta.json").write_text('["garbage"]')
    m = D.read_manifest(root)
    sha, size = D.file_record(d, ["meta.json"])
    m["shards"][0]["sha256"].update(sha)
    m["shards"][0]["bytes"].update(size)
    D.write_manifest(root, m)  # re-sealed with matching checksums
    rc, line = _run(["label", "--data", root, "--force", *LABEL], capsys)
    assert rc == 2 and "meta.json" in line, (rc, line)
    assert not (d / "labels.npz").exists()


# ------------------------------------------------------------ row 10: model.json means what its config says
@pytest.mark.parametrize("edit,match", [
    (lambda m: m.update(embodiments=m["embodiments"][::-1]), "embodiments"),
    (lambda m: m.update(use_adapter=False), "use_adapter"),
    (lambda m: m.update(proposer={"kind": "straight"}), "proposer.kind"),
])
def test_model_json_resealed_with_another_meaning_is_refused(edit, match, vl_model, tmp_path):
    d = _copy_model(vl_model[0], tmp_path / "m")
    export.load_model(d)  # the copy loads
    _reseal(d / "model.json", edit)
    with pytest.raises(IntegrityError, match=match):
        export.load_model(d)


# ----------------------------------------------------------------------- row 11: stale temporary files
def test_stale_temp_files_are_removed_by_the_next_writer(tmp_path, capsys):
    ck = tmp_path / "ck"
    checkpoint.save(ck, 1, {"w": np.ones(2, np.float32)})
    (ck / "step_00000002.safetensors.tmp").write_bytes(b"partial")  # a failed save of the old naming
    (ck / ".step_00000002.json.4194305.tmp").write_bytes(b"partial")  # of a dead process (pid > pid_max)
    checkpoint.save(ck, 3, {"w": np.ones(2, np.float32)})
    assert sorted(p.name for p in ck.iterdir()) == sorted(["step_00000001.safetensors", "step_00000001.json",
                                                          "step_00000003.safetensors", "step_00000003.json"])
    root = _write_dataset(tmp_path / "d")
    stale = root / "shard-00000" / ".labels.npz.4194305.tmp"
    stale.write_bytes(b"partial")
    stale_manifest = root / ".manifest.json.4194305.tmp"
    stale_manifest.write_bytes(b"{")
    rc, _ = _run(["label", "--data", root, *LABEL], capsys)
    assert rc == 0 and not stale.exists() and (root / "shard-00000" / "labels.npz").is_file()
    assert not stale_manifest.exists()
