"""The HTTP server, its micro-batcher and the robot-side client, on 127.0.0.1 with a free port.

Oracle: ``inference.predict`` on the same image, instruction, goal and embodiments (host-side path with
no HTTP, no batching, no padding). Servers always shut down (fixture finalisers); every concurrent test
is bounded in requests and time.
"""

import base64
import http.client
import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import make_tiny_cfg

from ctjax.deploy import export, inference, serve
from ctjax.deploy.client import CrossTracerClient, CrossTracerError, encode_image

ROOT = Path(__file__).resolve().parents[1]
TINY_BACKBONE = "random:vocab_size=30522,hidden=32,layers=1,heads=2,intermediate=64,max_position=64"
MAX_BODY = 64 << 10


@pytest.fixture(scope="module")
def model():
    cfg = make_tiny_cfg(**{"tracer.backbone": TINY_BACKBONE, "tracer.max_text_len": 8})
    return export.random_model(cfg, 5, proposer="vl_tracer")


@pytest.fixture(scope="module")
def server(model):
    srv = serve.CrossTracerServer(model, "127.0.0.1", 0, max_batch=4, max_wait_ms=20, max_body_bytes=MAX_BODY,
                                  max_image_side=256)
    srv.start()
    yield srv
    srv.shutdown()


def _image(h, w, seed):
    return (np.random.default_rng(seed).random((h, w, 3)) * 255).astype(np.uint8)


def _post(srv, path, body: bytes, ctype="application/json", headers=None):
    conn = http.client.HTTPConnection(srv.host, srv.port, timeout=30)
    try:
        conn.request("POST", path, body=body, headers={"Content-Type": ctype, **(headers or {})})
        r = conn.getresponse()
        return r.status, json.loads(r.read())
    finally:
        conn.close()


def _json_body(image=None, **fields):
    if image is not None:
        fields["image"] = base64.b64encode(image if isinstance(image, bytes) else encode_image(image)).decode()
    return json.dumps(fields).encode()


def test_health(server):
    h = CrossTracerClient(server.url).health()
    assert h["status"] == "ok" and h["model"]["image_size"] == 32 and h["model"]["proposer"] == "vl_tracer"
    assert h["buckets"] == [1, 2, 4] and h["model"]["embodiments"] == ["human", "legged", "wheeled", "bicycle"]


def test_trace_matches_predict_json_and_raw(server, model):
    im = _image(40, 56, 1)
    with CrossTracerClient(server.url) as c:
        a = c.trace(im, "go to the door", [20.0, 10.0], ["wheeled", "Legged Robot"])
        b = c.trace(im, "go to the door", [20.0, 10.0], ["wheeled", "legged"], raw=True)
        jpg = CrossTracerClient(server.url, fmt="jpeg").trace(im, None, None, [0])
    want = inference.predict(model, im, "go to the door", [20.0, 10.0], ["wheeled", "legged"])
    assert list(a["traces"]) == ["wheeled", "legged"] and a["image_size"] == [56, 40]
    for k, name in enumerate(["wheeled", "legged"]):
        for out in (a, b):
            np.testing.assert_allclose(out["traces"][name]["trace"], want["trace"][0, k], atol=1e-5)
            np.testing.assert_allclose(out["traces"][name]["trace_px"], want["trace_px"][0, k], atol=1e-3)
    np.testing.assert_allclose(a["t_init_px"], want["t_init_px"][0], atol=1e-3)
    assert a["traces"]["legged"]["navitrace_name"] == "Legged Robot" and a["traces"]["wheeled"]["id"] == 2
    assert set(a["timing"]) >= {"decode_ms", "queue_ms", "infer_ms", "total_ms", "batch_rows", "bucket"}
    assert list(jpg["traces"]) == ["human"] and jpg["traces"]["human"]["trace"].shape == (8, 2)


def test_concurrent_requests_are_batched_and_exact(server, model):
    jobs = [(_image(32, 32, 10 + i), ["go left", None, "follow the path"][i % 3], [[5.0, 6.0], None][i % 2],
             [["human"], ["bicycle", "wheeled"], ["legged"]][i % 3]) for i in range(8)]
    results, errors = {}, []

    def worker(w):
        try:
            with CrossTracerClient(server.url, timeout=60) as c:
                for i in range(w, len(jobs), 4):
                    results[i] = c.trace(*jobs[i])
        except Exception as e:  # noqa: BLE001
            errors.append(e)

    before = dict(server.service.batcher.stats)
    threads = [threading.Thread(target=worker, args=(w,)) for w in range(4)]
    t0 = time.time()
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert not errors and len(results) == len(jobs) and time.time() - t0 < 60
    stats = server.service.batcher.stats
    assert stats["requests"] - before["requests"] == len(jobs)
    assert stats["batches"] - before["batches"] < len(jobs)  # some requests shared a device call
    assert max(r["timing"]["batch_rows"] for r in results.values()) > 1
    for i, (im, instr, goal, embs) in enumerate(jobs):
        want = inference.predict(model, im, instr, goal, embs)
        for k, name in enumerate(embs):
            np.testing.assert_allclose(results[i]["traces"][name]["trace"], want["trace"][0, k], atol=1e-5)


def _png_header_only(w, h):
    good = encode_image(_image(4, 4, 0))
    return good[:16] + w.to_bytes(4, "big") + h.to_bytes(4, "big") + good[24:]


@pytest.mark.parametrize(
    "body, ctype, path, status, match",
    [
        (_json_body(b"this is not an image"), "application/json", "/v1/trace", 400, "image: not a PNG or JPEG"),
        (_json_body(encode_image(_image(8, 8, 0))[:40]), "application/json", "/v1/trace", 400, "image: could not be decoded"),
        (b"\x89PNG\r\n\x1a\n" + b"\x00" * 30, "image/png", "/v1/trace", 400, "invalid PNG header"),
        (_json_body(_png_header_only(5000, 10)), "application/json", "/v1/trace", 422, "5000x10 exceeds"),
        (_json_body(_image(300, 20, 0)), "application/json", "/v1/trace", 422, "300 exceeds|20x300 exceeds"),
        (_json_body(_image(8, 8, 0), embodiments=["tank"]), "application/json", "/v1/trace", 400, "unknown 'tank'"),
        (_json_body(_image(8, 8, 0), embodiments=[]), "application/json", "/v1/trace", 400, "non-empty list"),
        (_json_body(None, instruction="go"), "application/json", "/v1/trace", 400, "image: required"),
        (_json_body(_image(8, 8, 0), embodiment="human"), "application/json", "/v1/trace", 400, r"unknown field\(s\) \['embodiment'\]"),
        (_json_body(_image(8, 8, 0), goal_px=[1, 2, 3]), "application/json", "/v1/trace", 400, r"goal_px: expected \[x, y\]"),
        (_json_body(_image(8, 8, 0), goal_px=[9.0, 1.0]), "application/json", "/v1/trace", 400, "outside the 8x8 image"),
        (_json_body(_image(8, 8, 0), instruction=5), "application/json", "/v1/trace", 400, "instruction: expected a string"),
        (b"{not json", "application/json", "/v1/trace", 400, "invalid JSON"),
        (b"[1, 2]", "application/json", "/v1/trace", 400, "expected a JSON object"),
        (json.dumps({"image": "@@@"}).encode(), "application/json", "/v1/trace", 400, "not valid base64"),
        (b"x" * (MAX_BODY + 1), "application/json", "/v1/trace", 413, "exceeds the server's limit"),
        (encode_image(_image(8, 8, 0)), "text/plain", "/v1/trace", 415, "Content-Type 'text/plain'"),
        (encode_image(_image(8, 8, 0)), "image/png", "/v1/trace?goal_px=abc", 400, "goal_px: expected 'x,y'"),
        (encode_image(_image(8, 8, 0)), "image/png", "/v1/trace?embodiment=human", 400, "unknown parameter"),
        (b"{}", "application/json", "/v2/trace", 404, "no such endpoint"),
    ],
)
def test_bad_requests_get_4xx_json(server, body, ctype, path, status, match):
    import re

    got, obj = _post(server, path, body, ctype)
    assert got == status and obj["status"] == status
    assert re.search(match, obj["error"]), obj["error"]


def test_protocol_errors_and_server_survives(server):
    # no Content-Length: 411; chunked: 411; GET on the POST endpoint and unknown methods: 405; raw sockets
    for raw, status in [
        (b"POST /v1/trace HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n\r\n", 411),
        (b"POST /v1/trace HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n\r\n0\r\n\r\n", 411),
        (b"GET /v1/trace HTTP/1.1\r\nHost: x\r\n\r\n", 405),
        (b"POST /v1/trace HTTP/1.1\r\nHost: x\r\nContent-Length: -5\r\n\r\n", 400),
        (b"GET /a b HTTP/1.1\r\n\r\n", 400),
        (b"BREW /v1/trace HTTP/1.1\r\nHost: x\r\n\r\n", 405),
    ]:
        with socket.create_connection((server.host, server.port), timeout=10) as s:
            s.sendall(raw)
            data = b""
            while b"\r\n\r\n" not in data:
                chunk = s.recv(65536)
                if not chunk:
                    break
                data += chunk
            head, _, rest = data.partition(b"\r\n\r\n")
            assert int(head.split()[1]) == status, (raw, head)
            assert b"application/json" in head, head
    # a client that sends half a body and hangs up
    with socket.create_connection((server.host, server.port), timeout=10) as s:
        s.sendall(b"POST /v1/trace HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 1000\r\n\r\n{")
    with CrossTracerClient(server.url) as c:
        assert c.health()["status"] == "ok"
        out = c.trace(_image(32, 32, 3), "still alive", None, ["human"])
        assert out["traces"]["human"]["trace"].shape == (8, 2)
        with pytest.raises(CrossTracerError) as e:
            c.trace(_image(8, 8, 0), embodiments=["nope"])
        assert e.value.status == 400


def test_strict_size_and_batcher_limits(model):
    with serve.CrossTracerServer(model, "127.0.0.1", 0, max_batch=2, strict_size=True, warmup=False) as srv:
        c = CrossTracerClient(srv.url)
        with pytest.raises(CrossTracerError, match="expected 32x32") as e:
            c.trace(_image(40, 40, 0), embodiments=["human"])
        assert e.value.status == 422
        assert c.trace(_image(32, 32, 0), "ok", None, ["human"])["image_size"] == [32, 32]
        with pytest.raises(CrossTracerError, match="at most 2 per request"):
            c.trace(_image(32, 32, 0), None, None, [0, 1, 2])
        out = c.trace(_image(32, 32, 0), None, None, [0, "legged", "human", 1])  # duplicates collapse to 2 rows
        assert list(out["traces"]) == ["human", "legged"] and out["timing"]["batch_rows"] == 2
        c.close()
    with pytest.raises(ValueError, match="largest bucket 2 must be >= max_batch 4"):
        serve.MicroBatcher(model, max_batch=4, buckets=(1, 2))


@pytest.mark.slow
def test_cli_serve_subprocess_binds_localhost_and_stops(tmp_path, model):
    export.save_model(tmp_path / "model", model.cfg, model.adapter_params, model.tracer_params)
    proc = subprocess.Popen([sys.executable, "-m", "ctjax.cli", "serve", str(tmp_path), "--port", "0", "--no-warmup"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        url = None
        deadline = time.time() + 60
        while time.time() < deadline and url is None:
            line = proc.stdout.readline()
            if not line:
                break
            if "listening on" in line:
                url = line.strip().split()[-1]
        assert url and url.startswith("http://127.0.0.1:"), proc.stderr.read() if proc.poll() is not None else url
        assert CrossTracerClient(url).health()["status"] == "ok"
    finally:
        proc.terminate()
        try:
            assert proc.wait(timeout=20) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
