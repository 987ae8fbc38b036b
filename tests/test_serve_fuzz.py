"""The server under hostile but fair clients (issue 17), on 127.0.0.1 with a free port.

A set of at least 150 distinct malformed requests (request lines, headers, framing, timing, routing,
content types, JSON, images, query strings), each sent on its own raw socket: every one must get a
well-formed 4xx answer with a JSON body naming the problem and ``Connection: close``, the connection must
then be closed by the server, and nothing may hang (each exchange is bounded by a client timeout far
above the server's short test limits). The oracle is the HTTP/1.1 specification (RFC 9110/9112) and the
server's documented limits: the expected status is given per case. Then: request smuggling through
duplicate Content-Length gets one answer only, the connection and decode bounds hold, and the server
still answers a valid request exactly like ``inference.predict``.
"""

import base64
import json
import select
import socket
import struct
import threading
import time
import zlib
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from conftest import make_tiny_cfg

from ctjax.deploy import export, inference, serve
from ctjax.deploy.client import CrossTracerClient, CrossTracerError, encode_image

MAX_BODY = 64 << 10
HEADER_TIMEOUT, REQUEST_TIMEOUT = 1.0, 1.5
CLIENT_TIMEOUT = 10.0  # a "hang" is an exchange that takes longer than this


@pytest.fixture(scope="module")
def model():
    return export.random_model(make_tiny_cfg(**{"proposer.kind": "straight"}), 2)


@pytest.fixture(scope="module")
def server(model):
    srv = serve.CrossTracerServer(model, "127.0.0.1", 0, max_batch=2, max_body_bytes=MAX_BODY, max_image_side=256,
                                  warmup=False, header_timeout_s=HEADER_TIMEOUT, request_timeout_s=REQUEST_TIMEOUT,
                                  idle_timeout_s=1.0, max_connections=32)
    srv.start()
    yield srv
    srv.shutdown()


# ------------------------------------------------------------------------------------------ requests
def _image(h, w, seed=0):
    return (np.random.default_rng(seed).random((h, w, 3)) * 255).astype(np.uint8)


PNG8 = encode_image(_image(8, 8))


def _png_dims(w, h):
    return PNG8[:16] + w.to_bytes(4, "big") + h.to_bytes(4, "big") + PNG8[24:]


def _jpeg_sof_only():
    sof = b"\xff\xc0" + struct.pack(">HBHHB", 11, 8, 8, 8, 1) + b"\x01\x11\x00"
    return b"\xff\xd8" + sof + b"\xff\xd9"


def req(method="POST", target="/v1/trace", version="HTTP/1.1", headers=None, body=b"", ctype="application/json",
        cl=True) -> bytes:
    hs = [("Host", "x")] if headers is None else list(headers)
    if method == "POST" and ctype is not None:
        hs.append(("Content-Type", ctype))
    if cl and (body or method == "POST"):
        hs.append(("Content-Length", str(len(body))))
    head = f"{method} {target} {version}\r\n".encode("latin-1")
    return head + b"".join(f"{k}: {v}\r\n".encode("latin-1") for k, v in hs) + b"\r\n" + body


def jbody(**fields) -> bytes:
    return req(body=json.dumps(fields).encode())


def with_image(img=PNG8, **fields) -> bytes:
    return jbody(image=base64.b64encode(img).decode(), **{"goal_px": [4.0, 4.0], **fields})


def raw_png(query, body=PNG8) -> bytes:
    return req(target="/v1/trace?" + query, body=body, ctype="image/png")


def headers_plus(*extra, method="GET", target="/healthz") -> bytes:
    return f"{method} {target} HTTP/1.1\r\nHost: x\r\n".encode() + b"".join(extra) + b"\r\n"


def _slow(parts, gap):
    """A case sent in pieces ``gap`` seconds apart (a slow or stalled client)."""
    return ("slow", parts, gap)


def _stall_after(data):
    """Send ``data`` and then nothing more (the socket stays open)."""
    return ("slow", [data], 0.0)


def _half_close(data):
    return ("half_close", data)


CASES = [
    # ---- request line
    *[(f"method-{m}", f"{m} /v1/trace HTTP/1.1\r\nHost: x\r\n\r\n".encode(), 405)
      for m in ("BREW", "PUT", "DELETE", "PATCH", "OPTIONS", "TRACE", "CONNECT", "PROPFIND", "post", "Get")],
    ("target-with-space", b"GET /a b HTTP/1.1\r\nHost: x\r\n\r\n", 400),
    ("no-version", b"GET /healthz\r\nHost: x\r\n\r\n", 400),
    ("http-2.0", b"GET /healthz HTTP/2.0\r\nHost: x\r\n\r\n", 400),
    ("http-1.2", b"GET /healthz HTTP/1.2\r\nHost: x\r\n\r\n", 400),
    ("http-0.9", b"GET /healthz HTTP/0.9\r\n\r\n", 400),
    ("lowercase-version", b"GET /healthz http/1.1\r\nHost: x\r\n\r\n", 400),
    ("double-space", b"GET  /healthz HTTP/1.1\r\nHost: x\r\n\r\n", 400),
    ("tabs", b"GET\t/healthz\tHTTP/1.1\r\nHost: x\r\n\r\n", 400),
    ("leading-space", b" GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n", 400),
    ("four-parts", b"GET /healthz HTTP/1.1 extra\r\nHost: x\r\n\r\n", 400),
    ("target-no-slash", b"GET healthz HTTP/1.1\r\nHost: x\r\n\r\n", 400),
    ("absolute-form", b"GET http://x/healthz HTTP/1.1\r\nHost: x\r\n\r\n", 400),
    ("asterisk-form", b"OPTIONS * HTTP/1.1\r\nHost: x\r\n\r\n", 400),
    ("nul-in-target", b"GET /he\x00althz HTTP/1.1\r\nHost: x\r\n\r\n", 400),
    ("utf8-in-target", "GET /h\u00e9 HTTP/1.1\r\nHost: x\r\n\r\n".encode(), 400),
    ("control-in-method", b"G\x01T /healthz HTTP/1.1\r\nHost: x\r\n\r\n", 400),
    ("method-only", b"GET\r\n\r\n", 400),
    ("empty-request-line", b"\r\n\r\n\r\nX\r\n\r\n", 400),
    ("uri-9000", b"GET /" + b"a" * 9000 + b" HTTP/1.1\r\nHost: x\r\n\r\n", 414),
    ("request-line-no-end", _stall_after(b"GET /" + b"a" * 20000), 414),
    ("tls-client-hello", _stall_after(b"\x16\x03\x01\x02\x00\x01\x00\x01\xfc\x03\x03" + bytes(range(32))), 400),
    ("tls-client-hello-no-lf", _stall_after(b"\x16\x03\x01\x02\x00\x01\x00\x01\xfc\x03\x03" + bytes(range(11, 43))), 408),
    ("binary-garbage", bytes(np.random.default_rng(0).integers(0, 256, 300, dtype=np.uint8)).replace(b"\r\n", b"..")
     + b"\r\n\r\n", 400),
    ("only-empty-lines", _stall_after(b"\r\n\r\n"), 408),
    ("nothing-sent", _stall_after(b""), 408),
    ("partial-request-line", _stall_after(b"POST /v1/tr"), 408),
    ("partial-request-line-then-close", _half_close(b"POST /v1/tr"), 400),
    # ---- header syntax
    ("header-no-colon", headers_plus(b"X-Foo bar\r\n"), 400),
    ("space-before-colon", headers_plus(b"X-Foo : bar\r\n"), 400),
    ("obs-fold", headers_plus(b"X-Foo: bar\r\n baz\r\n"), 400),
    ("tab-fold", headers_plus(b"X-Foo: bar\r\n\tbaz\r\n"), 400),
    ("non-token-name", headers_plus(b"X(Foo): bar\r\n"), 400),
    ("empty-name", headers_plus(b": bar\r\n"), 400),
    ("nul-in-value", headers_plus(b"X-Foo: a\x00b\r\n"), 400),
    ("del-in-value", headers_plus(b"X-Foo: a\x7fb\r\n"), 400),
    ("escape-in-value", headers_plus(b"X-Foo: a\x1b[31mb\r\n"), 400),
    ("bare-cr-in-value", headers_plus(b"X-Foo: a\rb\r\n"), 400),
    ("bare-lf-lines", b"GET /healthz HTTP/1.1\nHost: x\n\n", 400),
    ("bare-lf-header", b"GET /healthz HTTP/1.1\r\nHost: x\nX-Foo: y\r\n\r\n", 400),
    ("100-headers", headers_plus(*[f"X-H{i}: v\r\n".encode() for i in range(100)]), 431),
    ("40k-header", headers_plus(b"X-Big: " + b"v" * 40000 + b"\r\n"), 431),
    ("header-section-no-end", _stall_after(b"GET /healthz HTTP/1.1\r\n" + b"X-A: b\r\n" * 6000), 431),
    ("missing-host", b"GET /healthz HTTP/1.1\r\n\r\n", 400),
    ("duplicate-host", headers_plus(b"Host: y\r\n"), 400),
    # ---- framing
    ("cl-duplicate-same", req(headers=[("Host", "x"), ("Content-Length", "2")], body=b"{}"), 400),
    ("cl-conflicting", b"POST /v1/trace HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
     b"Content-Length: 2\r\nContent-Length: 5\r\n\r\n{}", 400),
    *[(f"cl-{name}", b"POST /v1/trace HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: "
       + v + b"\r\n\r\n{}", 400)
      for name, v in [("list", b"2, 2"), ("plus", b"+2"), ("negative", b"-1"), ("hex", b"0x2"), ("exponent", b"2e0"),
                      ("empty", b""), ("space-inside", b"1 0"), ("letters", b"two"), ("fullwidth", "\uff12".encode()),
                      ("decimal", b"2.0"), ("41-digits", b"9" * 41)]],
    ("cl-over-limit", b"POST /v1/trace HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: "
     + str(MAX_BODY + 1).encode() + b"\r\n\r\n{}", 413),
    ("cl-30-digits", b"POST /v1/trace HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: "
     + b"9" * 30 + b"\r\n\r\n{}", 413),
    ("body-over-limit", req(body=b"x" * (MAX_BODY + 1)), 413),
    ("cl-and-te", b"POST /v1/trace HTTP/1.1\r\nHost: x\r\nContent-Length: 5\r\nTransfer-Encoding: chunked\r\n\r\n"
     b"0\r\n\r\n", 400),
    ("te-chunked", b"POST /v1/trace HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n\r\n0\r\n\r\n", 411),
    ("te-gzip", b"POST /v1/trace HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: gzip\r\nContent-Length: 0\r\n\r\n", 400),
    ("te-identity-only", b"POST /v1/trace HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: identity\r\n\r\n", 411),
    ("te-space-before-colon", b"POST /v1/trace HTTP/1.1\r\nHost: x\r\nTransfer-Encoding : chunked\r\n\r\n", 400),
    ("post-no-cl", b"POST /v1/trace HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n\r\n{}", 411),
    ("expect-continue-too-large", b"POST /v1/trace HTTP/1.1\r\nHost: x\r\nExpect: 100-continue\r\n"
     b"Content-Length: 99999999\r\n\r\n", 413),
    ("expect-other", b"POST /v1/trace HTTP/1.1\r\nHost: x\r\nExpect: 200-ok\r\nContent-Length: 2\r\n\r\n{}", 417),
    ("body-short-then-stall", _stall_after(req(body=b"{}")[:-2] + b"{"), 408),
    ("body-short-then-close", _half_close(req(body=b'{"image": "abc"}')[:-5]), 400),
    ("cl-longer-than-body", _stall_after(b"POST /v1/trace HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                                         b"Content-Length: 100\r\n\r\n{}"), 408),
    ("headers-dribbled", _slow([b"GET /healthz HTTP/1.1\r\n"] + [b"X-A: b\r\n"] * 12, 0.15), 408),
    ("body-dribbled", _slow([req(body=b"{" + b" " * 20 + b"}")[:-22]] + [b" "] * 12 + [b"{}"], 0.15), 408),
    # ---- routing
    ("get-unknown-path", b"GET /nope HTTP/1.1\r\nHost: x\r\n\r\n", 404),
    ("post-unknown-path", req(target="/v2/trace", body=b"{}"), 404),
    ("get-trace", b"GET /v1/trace HTTP/1.1\r\nHost: x\r\n\r\n", 405),
    ("head-trace", b"HEAD /v1/trace HTTP/1.1\r\nHost: x\r\n\r\n", 405),
    ("post-healthz", req(target="/healthz", body=b"{}"), 405),
    ("delete-healthz", b"DELETE /healthz HTTP/1.1\r\nHost: x\r\n\r\n", 405),
    ("trailing-slash", b"GET /healthz/ HTTP/1.1\r\nHost: x\r\n\r\n", 404),
    ("double-slash", b"GET //healthz HTTP/1.1\r\nHost: x\r\n\r\n", 404),
    ("dot-segments", b"GET /v1/../healthz HTTP/1.1\r\nHost: x\r\n\r\n", 404),
    ("percent-dots", b"GET /%2e%2e/healthz HTTP/1.1\r\nHost: x\r\n\r\n", 404),
    ("get-body-over-limit", b"GET /healthz HTTP/1.1\r\nHost: x\r\nContent-Length: 99999999\r\n\r\n", 413),
    # ---- content types
    *[(f"ctype-{c or 'missing'}", req(body=b"{}", ctype=c), 415)
      for c in ("text/plain", None, "multipart/form-data", "application/json-patch+json", "image/gif",
                "application/x-www-form-urlencoded")],
    # ---- JSON body
    ("json-empty", req(body=b""), 400),
    ("json-broken", req(body=b"{not json"), 400),
    ("json-array", req(body=b"[1, 2]"), 400),
    ("json-null", req(body=b"null"), 400),
    ("json-true", req(body=b"true"), 400),
    ("json-string", req(body=b'"image"'), 400),
    ("json-number", req(body=b"42"), 400),
    ("json-nested-10000", req(body=b"[" * 10000 + b"]" * 10000), 400),
    ("json-nested-in-field", req(body=b'{"image": ' + b"[" * 10000 + b"]" * 10000 + b"}"), 400),
    ("json-nested-objects", req(body=b'{"a":' * 5000 + b"1" + b"}" * 5000), 400),
    ("json-5000-digit-int", req(body=b'{"goal_px": [' + b"7" * 5000 + b', 1]}'), 400),
    ("json-31-digit-int", req(body=b'{"goal_px": [' + b"1" * 31 + b', 1]}'), 400),
    ("json-1e400", req(body=b'{"goal_px": [1e400, 1]}'), 400),
    ("json-minus-1e400", req(body=b'{"goal_px": [-1e400, 1]}'), 400),
    ("json-nan", req(body=b'{"goal_px": [NaN, 1]}'), 400),
    ("json-infinity", req(body=b'{"goal_px": [Infinity, 1]}'), 400),
    ("json-minus-infinity", req(body=b'{"goal_px": [-Infinity, 1]}'), 400),
    ("json-invalid-utf8", req(body=b'{"instruction": "\xff\xfe"}'), 400),
    ("json-utf16", req(body='{"instruction": "go"}'.encode("utf-16")), 400),
    ("json-utf8-bom", req(body=b"\xef\xbb\xbf{}"), 400),
    ("json-trailing-garbage", req(body=b"{} {}"), 400),
    ("json-single-quotes", req(body=b"{'image': 'x'}"), 400),
    ("json-unknown-field", with_image(embodiment="human"), 400),
    ("json-many-unknown-fields", jbody(**{f"f{i}": i for i in range(50)}), 400),
    ("image-missing", jbody(instruction="go"), 400),
    ("image-null", jbody(image=None), 400),
    ("image-empty", jbody(image=""), 400),
    ("image-number", jbody(image=5), 400),
    ("image-list", jbody(image=[1, 2, 3]), 400),
    ("image-object", jbody(image={"png": "x"}), 400),
    ("image-bad-base64", jbody(image="@@@"), 400),
    ("image-base64-newlines", jbody(image=base64.encodebytes(PNG8).decode()), 400),
    ("image-base64-star", jbody(image=base64.b64encode(PNG8).decode()[:20] + "*" + base64.b64encode(PNG8).decode()[20:]),
     400),
    ("image-text", with_image(b"this is not an image"), 400),
    ("image-truncated-png", with_image(PNG8[:40]), 400),
    ("image-png-header-only", with_image(b"\x89PNG\r\n\x1a\n" + b"\x00" * 30), 400),
    ("image-png-bad-ihdr", with_image(PNG8[:12] + b"XXXX" + PNG8[16:]), 400),
    ("image-png-crc-broken", with_image(PNG8[:29] + bytes([PNG8[29] ^ 0xFF]) + PNG8[30:]), 400),
    ("image-png-zero-width", with_image(_png_dims(0, 8)), 422),
    ("image-png-5000x10", with_image(_png_dims(5000, 10)), 422),
    ("image-png-2^31", with_image(_png_dims(2**31, 2**31)), 422),
    ("image-300x20", with_image(encode_image(_image(20, 300))), 422),
    ("image-jpeg-garbage", with_image(b"\xff\xd8\xff" + b"\x00" * 50), 400),
    ("image-jpeg-sof-only", with_image(_jpeg_sof_only()), 400),
    ("image-jpeg-truncated", with_image(encode_image(_image(16, 16), "jpeg")[:200]), 400),
    ("image-gif", with_image(b"GIF89a\x01\x00\x01\x00\x00\x00\x00;"), 400),
    ("image-bmp", with_image(b"BM" + b"\x00" * 60), 400),
    ("image-zlib-bomb-header", with_image(b"\x89PNG\r\n\x1a\n" + zlib.compress(b"\x00" * 100000)), 400),
    ("image-data-uri-garbage", jbody(image="data:image/png;base64,@@@@"), 400),
    ("instruction-number", with_image(instruction=5), 400),
    ("instruction-list", with_image(instruction=["go"]), 400),
    ("instruction-object", with_image(instruction={"t": "go"}), 400),
    ("instruction-true", with_image(instruction=True), 400),
    ("instruction-too-long", with_image(instruction="go " * 700), 400),
    ("instruction-lone-surrogate", req(body=b'{"image": "' + base64.b64encode(PNG8) + b'", "goal_px": [4, 4], '
                                       b'"instruction": "\\ud800"}'), 400),
    ("goal-string", with_image(goal_px="4,4"), 400),
    ("goal-one", with_image(goal_px=[4]), 400),
    ("goal-three", with_image(goal_px=[4, 4, 4]), 400),
    ("goal-bools", with_image(goal_px=[True, False]), 400),
    ("goal-nested", with_image(goal_px=[[4], [4]]), 400),
    ("goal-object", with_image(goal_px={"x": 4, "y": 4}), 400),
    ("goal-strings", with_image(goal_px=["4", "4"]), 400),
    ("goal-negative", with_image(goal_px=[-1, 4]), 400),
    ("goal-outside", with_image(goal_px=[9, 1]), 400),
    ("goal-huge", with_image(goal_px=[1e300, 1]), 400),
    ("goal-null-straight-proposer", with_image(goal_px=None), 400),
    ("emb-empty", with_image(embodiments=[]), 400),
    ("emb-unknown", with_image(embodiments=["tank"]), 400),
    ("emb-id-99", with_image(embodiments=[99]), 400),
    ("emb-id-negative", with_image(embodiments=[-1]), 400),
    ("emb-float", with_image(embodiments=[1.5]), 400),
    ("emb-bool", with_image(embodiments=[True]), 400),
    ("emb-null", with_image(embodiments=[None]), 400),
    ("emb-nested", with_image(embodiments=[[0]]), 400),
    ("emb-object", with_image(embodiments=[{"a": 1}]), 400),
    ("emb-65", with_image(embodiments=["human"] * 65), 400),
    ("emb-string-unknown", with_image(embodiments="tank"), 400),
    ("emb-dict", with_image(embodiments={}), 400),
    ("emb-true", with_image(embodiments=True), 400),
    ("emb-int-out-of-range", with_image(embodiments=7), 400),
    ("emb-long-name", with_image(embodiments=["x" * 100]), 400),
    ("emb-more-than-max-batch", with_image(embodiments=[0, 1, 2]), 400),
    ("emb-all-over-max-batch", with_image(embodiments=["human", "legged", "wheeled", "bicycle", "Human"]), 400),
    # ---- raw image body with the rest in the query string
    ("q-goal-abc", raw_png("goal_px=abc"), 400),
    ("q-goal-nan", raw_png("goal_px=nan,1"), 400),
    ("q-goal-inf", raw_png("goal_px=inf,1"), 400),
    ("q-goal-1e400", raw_png("goal_px=1e400,1"), 400),
    ("q-goal-three", raw_png("goal_px=1,2,3"), 400),
    ("q-goal-empty", raw_png("goal_px="), 400),
    ("q-goal-outside", raw_png("goal_px=100,100"), 400),
    ("q-goal-last-wins", raw_png("goal_px=1,2&goal_px=abc"), 400),
    ("q-goal-percent-garbage", raw_png("goal_px=%ff%fe,1"), 400),
    ("q-unknown-param", raw_png("embodiment=human&goal_px=1,1"), 400),
    ("q-emb-empty", raw_png("embodiments=&goal_px=1,1"), 400),
    ("q-emb-unknown", raw_png("embodiments=tank&goal_px=1,1"), 400),
    ("q-20-params", raw_png("&".join(f"instruction=a{i}" for i in range(20))), 400),
    ("q-instruction-too-long", raw_png("goal_px=1,1&instruction=" + "a" * 2500), 400),
    ("q-no-goal-straight", raw_png("embodiments=human"), 400),
    ("raw-not-an-image", raw_png("goal_px=1,1", b"hello"), 400),
    ("raw-empty-body", raw_png("goal_px=1,1", b""), 400),
    ("raw-truncated-png", raw_png("goal_px=1,1", PNG8[:30]), 400),
    ("raw-oversized-dims", raw_png("goal_px=1,1", _png_dims(9000, 9000)), 422),
]


# ---------------------------------------------------------------------------------------------- client
def _read_answer(s: socket.socket, t_end: float):
    data = b""
    while b"\r\n\r\n" not in data:
        s.settimeout(max(0.01, t_end - time.monotonic()))
        chunk = s.recv(65536)
        if not chunk:
            break
        data += chunk
    head, _, rest = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    status_line = lines[0].split(" ", 2)
    headers = {}
    for ln in lines[1:]:
        k, _, v = ln.partition(":")
        headers[k.strip().lower()] = v.strip()
    n = int(headers.get("content-length", "0"))
    while len(rest) < n:
        s.settimeout(max(0.01, t_end - time.monotonic()))
        chunk = s.recv(65536)
        if not chunk:
            break
        rest += chunk
    return status_line, headers, rest[:n], rest[n:]


def exchange(case, timeout: float = CLIENT_TIMEOUT) -> dict:
    """Send one case on a fresh connection; return status, headers, body and whether the server closed."""
    t0 = time.monotonic()
    t_end = t0 + timeout
    with socket.create_connection(("127.0.0.1", PORT[0]), timeout=timeout) as s:
        try:
            if isinstance(case, tuple) and case[0] == "slow":
                for part in case[1]:
                    if select.select([s], [], [], 0)[0]:
                        break  # the server has answered: stop sending, read it
                    s.sendall(part)
                    time.sleep(case[2])
            elif isinstance(case, tuple) and case[0] == "half_close":
                s.sendall(case[1])
                s.shutdown(socket.SHUT_WR)
            else:
                s.sendall(case)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the server answered and closed before we finished sending; read its answer
        status_line, headers, body, extra = _read_answer(s, t_end)
        closed = False
        try:
            s.settimeout(max(0.01, min(3.0, t_end - time.monotonic())))
            while True:
                chunk = s.recv(65536)
                if not chunk:
                    closed = True
                    break
                extra += chunk
        except TimeoutError:
            pass
        except ConnectionResetError:
            closed = True
    return {"status_line": status_line, "headers": headers, "body": body, "extra": extra, "closed": closed,
            "elapsed": time.monotonic() - t0}


PORT = [0]
serve_client_errors = (ConnectionError, OSError, CrossTracerError)


def test_fuzz_set_gets_only_4xx_no_hangs(server):
    PORT[0] = server.port
    names = [c[0] for c in CASES]
    assert len(set(names)) == len(names) >= 150, (len(set(names)), len(names))
    assert len({repr(c[1]) for c in CASES}) == len(CASES)  # distinct requests
    with ThreadPoolExecutor(4) as pool:  # the slow cases overlap; each exchange is bounded
        results = list(pool.map(lambda c: exchange(c[1]), CASES))
    bad = []
    for (name, _, want), r in zip(CASES, results):
        sl = r["status_line"]
        head = name.startswith("head-")  # HEAD: the same status and headers, no body (RFC 9110 9.3.2)
        try:
            status = int(sl[1])
            obj = {"status": status, "error": "(HEAD)"} if head and not r["body"] else json.loads(r["body"])
        except (IndexError, ValueError):
            bad.append((name, "malformed answer", sl, r["body"][:100]))
            continue
        problems = []
        if sl[0] != "HTTP/1.1":
            problems.append(f"status line {sl}")
        if status != want:
            problems.append(f"status {status}, expected {want}")
        if not (400 <= status < 500):
            problems.append("not a 4xx")
        if obj.get("status") != status or not obj.get("error"):
            problems.append(f"body {obj}")
        if r["headers"].get("connection", "").lower() != "close" or not r["closed"] or r["extra"]:
            problems.append(f"connection not closed after the error ({r['headers'].get('connection')}, "
                            f"closed={r['closed']}, extra={r['extra'][:60]!r})")
        if r["elapsed"] > 3 * REQUEST_TIMEOUT + 2:
            problems.append(f"took {r['elapsed']:.1f} s")
        if problems:
            bad.append((name, problems, obj.get("error", "")[:100]))
    assert not bad, "\n".join(map(str, bad))
    if (h := CrossTracerClient(server.url).health())["status"] != "ok":
        raise AssertionError(h)


def test_duplicate_content_length_cannot_smuggle_a_second_request(server):
    PORT[0] = server.port
    smuggled = b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n"
    raw = (b"POST /v1/trace HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 0\r\n"
           b"Content-Length: " + str(len(smuggled)).encode() + b"\r\n\r\n" + smuggled)
    r = exchange(raw)
    assert int(r["status_line"][1]) == 400 and "Content-Length" in json.loads(r["body"])["error"]
    assert r["closed"] and r["extra"] == b""  # one answer only: the smuggled GET was never parsed


def test_valid_requests_still_exact_and_keep_alive(server, model):
    PORT[0] = server.port
    im = _image(24, 40, 5)
    with CrossTracerClient(server.url) as c:
        a = c.trace(im, None, [10.0, 12.0], ["legged", "human"])
        b = c.trace(im, None, [10.0, 12.0], ["legged", "human"], raw=True)
    want = inference.predict(model, im, None, [10.0, 12.0], ["legged", "human"])
    for out in (a, b):
        for k, name in enumerate(["legged", "human"]):
            np.testing.assert_allclose(out["traces"][name]["trace"], want["trace"][0, k], atol=1e-5)
    # two requests on one kept-alive connection, then HEAD
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as s:
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\nHEAD /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        sl, hd, body, extra = _read_answer(s, time.monotonic() + 10)
        assert sl[1] == "200" and json.loads(body)["status"] == "ok" and "connection" not in hd
        data = extra
        while b"\r\n\r\n" not in data:
            data += s.recv(65536)
        assert data.startswith(b"HTTP/1.1 200 ") and data.endswith(b"\r\n\r\n")  # HEAD: headers only


def test_connection_limit_answers_503_and_recovers(model):
    with serve.CrossTracerServer(model, "127.0.0.1", 0, warmup=False, max_connections=3, header_timeout_s=5.0) as srv:
        held = [socket.create_connection(("127.0.0.1", srv.port), timeout=10) for _ in range(3)]
        try:
            time.sleep(0.2)
            with socket.create_connection(("127.0.0.1", srv.port), timeout=10) as s:
                data = s.recv(65536)
                assert data.startswith(b"HTTP/1.1 503 ") and b"3 connections open" in data
        finally:
            for s in held:
                s.close()
        assert srv.httpd.stats["refused_busy"] == 1
        deadline = time.monotonic() + 10
        while True:  # slots free as the held connections' threads see them closed
            try:
                assert CrossTracerClient(srv.url, timeout=10).health()["status"] == "ok"
                break
            except serve_client_errors:
                assert time.monotonic() < deadline, "the server did not recover its connection slots"
                time.sleep(0.2)


def test_slow_clients_are_cut_off_at_the_total_request_time(model):
    """Slow-header and slow-body clients are answered 408 and closed once the total request time is up,
    however steadily they dribble; a normal client is served meanwhile."""
    with serve.CrossTracerServer(model, "127.0.0.1", 0, warmup=False, header_timeout_s=0.6, request_timeout_s=1.0,
                                 max_connections=16) as srv:
        PORT[0] = srv.port
        slow = [_slow([b"GET /healthz HTTP/1.1\r\n"] + [b"X-A: b\r\n"] * 40, 0.1)] * 4 + \
               [_slow([req(body=b"{" + b" " * 60 + b"}")[:-62]] + [b" "] * 40, 0.1)] * 4
        with ThreadPoolExecutor(8) as pool:
            futs = [pool.submit(exchange, c) for c in slow]
            time.sleep(0.2)
            assert CrossTracerClient(srv.url, timeout=10).health()["status"] == "ok"
            results = [f.result() for f in futs]
    for r in results:
        assert int(r["status_line"][1]) == 408 and r["closed"], r
        assert r["elapsed"] < 1.0 + 1.5  # the client would keep sending for 4 s; the request time is 1 s


def test_concurrent_decodes_are_bounded(model, monkeypatch):
    """With ``max_decodes = 2`` at most two requests are in the decode stage at once, although 6 clients
    ask at the same time and each decode is slowed down so that they would overlap."""
    real = serve.decode_image

    def slow_decode(*a, **k):
        time.sleep(0.3)
        return real(*a, **k)

    monkeypatch.setattr(serve, "decode_image", slow_decode)
    with serve.CrossTracerServer(model, "127.0.0.1", 0, warmup=False, max_decodes=2, max_batch=4) as srv:
        errors = []

        def one(i):
            try:
                CrossTracerClient(srv.url, timeout=60).trace(_image(16, 16, i), None, [8.0, 8.0], ["human"])
            except Exception as e:  # noqa: BLE001
                errors.append(e)

        threads = [threading.Thread(target=one, args=(i,)) for i in range(6)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
        assert not errors, errors
        assert srv.service.decode_stats["max_active"] == 2 and srv.service.decode_stats["active"] == 0


def test_client_reports_an_early_413_instead_of_a_broken_pipe(model):
    from ctjax.deploy.client import CrossTracerError

    with serve.CrossTracerServer(model, "127.0.0.1", 0, warmup=False, max_body_bytes=64 << 10) as srv:
        c = CrossTracerClient(srv.url, timeout=20)
        with pytest.raises(CrossTracerError) as e:
            c.trace(b"\x89PNG" + b"\0" * (8 << 20), None, [1.0, 1.0], ["human"], raw=True)
        assert e.value.status == 413 and "exceeds the server's limit of 65536 bytes" in e.value.message
        assert c.health()["status"] == "ok"  # and the client reconnects
