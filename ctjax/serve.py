"""HTTP inference server for robot-side clients (the paper's deployment: robots send camera frames over
WiFi, a workstation GPU returns traces). Standard library only (``http.server``).

    ctjax serve RUN --host 127.0.0.1 --port 8000 [--max-batch 16] [--max-wait-ms 2] [--max-body-mb 16]

Endpoints
  GET  /healthz    {"status": "ok", "model": {...}, "stats": {...}}
  POST /v1/trace   one image, its goal, one or several embodiments -> traces

``POST /v1/trace`` accepts either
  * ``Content-Type: application/json``: ``{"image": "<base64 PNG or JPEG>", "instruction": "..." | null,
    "goal_px": [x, y] | null, "embodiments": ["wheeled", "legged", ...]}``, or
  * ``Content-Type: image/png`` / ``image/jpeg`` with the raw file as body and the rest in the query
    string: ``/v1/trace?instruction=go+to+the+door&goal_px=120,80&embodiments=wheeled,legged``.
Pixels are ``[x, y] = [col, row]`` of the sent image (any size; resized with cv2.INTER_AREA to the model
size unless the server runs with ``--strict-size``). ``embodiments`` defaults to all of the model's.
The answer::

    {"image_size": [W, H], "model": {...},
     "t_init": [[x, y] * N], "t_init_px": [[u, v] * N],
     "traces": {"wheeled": {"id": 2, "navitrace_name": "Wheeled Robot", "trace": [[x, y] * N],
                            "trace_px": [[u, v] * N]}, ...},
     "timing": {"decode_ms", "queue_ms", "infer_ms", "total_ms", "batch_rows", "bucket"}}

Bad requests get a 4xx JSON ``{"error": "...", "status": code}`` (400 malformed / missing / unknown
field or embodiment, 404, 405, 411 no Content-Length, 413 body over the limit, 415 content type,
422 image of the wrong size); the server never goes down for a request.

Micro-batching: handler threads decode and tokenize, then put their rows (one per embodiment) on a
queue; one batching thread takes the first request, then whatever else is queued or still being
decoded, waiting at most ``max_wait_ms`` (a lone request does not wait) and up to ``max_batch`` rows,
runs the proposer once per image and the CE-Adapter once per (image, embodiment) row, each padded to
the next bucket size (powers of two up to ``max_batch``) so ``jit`` never recompiles after warm-up,
and hands each request its rows back. Rows are independent
(GroupNorm/LayerNorm are per sample), so batching and padding never change a result.
"""

from __future__ import annotations

import base64
import binascii
import concurrent.futures
import http
import http.server
import ipaddress
import json
import queue
import signal
import sys
import threading
import time
import urllib.parse
from pathlib import Path

import numpy as np

from ctjax import inference

JSON_FIELDS = ("image", "instruction", "goal_px", "embodiments")
MAX_INSTRUCTION_CHARS = 2000


class RequestError(Exception):
    """A client error: HTTP status and message."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status
        self.message = message


# --------------------------------------------------------------------------------------------- images
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def image_dims(data: bytes) -> tuple[str, int, int]:
    """(format, width, height) from a PNG or JPEG header, without decoding; RequestError otherwise."""
    if data[:8] == _PNG_MAGIC:
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise RequestError(400, "image: truncated or invalid PNG header")
        return "png", int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if data[:3] == b"\xff\xd8\xff":
        i = 2
        while i + 4 <= len(data):
            if data[i] != 0xFF:
                break
            marker = data[i + 1]
            if marker == 0xFF:  # fill byte
                i += 1
                continue
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                i += 2
                continue
            seg = int.from_bytes(data[i + 2 : i + 4], "big")
            if marker in _JPEG_SOF:
                if i + 9 > len(data):
                    break
                return "jpeg", int.from_bytes(data[i + 7 : i + 9], "big"), int.from_bytes(data[i + 5 : i + 7], "big")
            i += 2 + seg
        raise RequestError(400, "image: truncated or invalid JPEG (no frame header found)")
    raise RequestError(400, "image: not a PNG or JPEG file (expected PNG or JPEG bytes, or base64 of them)")


def decode_image(data: bytes, *, max_side: int, strict_size: int | None = None) -> np.ndarray:
    """PNG/JPEG bytes -> uint8 RGB [H, W, 3], with the size checked before decoding."""
    import cv2

    _, w, h = image_dims(data)
    if w < 1 or h < 1:
        raise RequestError(422, f"image: empty ({w}x{h})")
    if w > max_side or h > max_side:
        raise RequestError(422, f"image: {w}x{h} exceeds the server's limit of {max_side} pixels a side")
    if strict_size is not None and (w, h) != (strict_size, strict_size):
        raise RequestError(422, f"image: expected {strict_size}x{strict_size} (server runs with --strict-size), got {w}x{h}")
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise RequestError(400, "image: could not be decoded (corrupt PNG/JPEG data)")
    return np.ascontiguousarray(bgr[..., ::-1])


# -------------------------------------------------------------------------------------------- batcher
class _Job:
    __slots__ = ("rows", "n", "future", "t_submit")

    def __init__(self, rows, future):
        self.rows = rows
        self.n = int(rows[0].shape[0])
        self.future = future
        self.t_submit = time.perf_counter()


def default_buckets(max_batch: int) -> tuple[int, ...]:
    b, out = 1, []
    while b < max_batch:
        out.append(b)
        b *= 2
    return tuple(out) + (max_batch,)


class MicroBatcher:
    """One thread that runs the jitted inference on batches collected from many request threads."""

    def __init__(self, model, *, max_batch: int = 16, max_wait_ms: float = 2.0, buckets=None):
        if max_batch < 1:
            raise ValueError(f"max_batch: must be >= 1, got {max_batch}")
        self.model = model
        self.max_batch = int(max_batch)
        self.max_wait = float(max_wait_ms) / 1000.0
        self.buckets = tuple(sorted(set(buckets))) if buckets else default_buckets(self.max_batch)
        if self.buckets[-1] < self.max_batch:
            raise ValueError(f"buckets: the largest bucket {self.buckets[-1]} must be >= max_batch {self.max_batch}")
        self.propose, self.refine = inference.make_stage_fns(model)  # jit caches shared per config
        self.q: queue.Queue = queue.Queue()
        self.stats = {"batches": 0, "rows": 0, "requests": 0, "max_rows_in_batch": 0}
        self._stop = threading.Event()
        self._carry: _Job | None = None
        self._arriving = 0  # requests being parsed now: worth waiting for, up to max_wait
        self._arriving_lock = threading.Lock()
        self._thread = threading.Thread(target=self._loop, name="ctjax-batcher", daemon=True)
        self._thread.start()

    def bucket(self, n: int) -> int:
        for b in self.buckets:
            if b >= n:
                return b
        raise ValueError(f"{n} rows exceed the largest bucket {self.buckets[-1]}")

    def dummy_rows(self, n: int) -> list[np.ndarray]:
        s, lt = self.model.cfg.data.image_size, inference.text_len(self.model)
        return [np.zeros((n, s, s, 3), np.float32), np.zeros((n, lt), np.int32), np.zeros((n, lt), bool),
                np.zeros((n, 2), np.float32), np.zeros((n,), bool), np.ones((n,), bool), np.zeros((n,), np.int32)]

    def warmup(self) -> float:
        """Compile every bucket now (so no request waits for XLA); returns the seconds it took."""
        t0 = time.perf_counter()
        for b in self.buckets:
            rows = self.dummy_rows(b)
            t_init = np.asarray(self.propose(*rows[:6]))
            np.asarray(self.refine(rows[0], t_init, rows[6]))
        return time.perf_counter() - t0

    def run_rows(self, jobs: list[_Job]) -> tuple[np.ndarray, np.ndarray, int, int]:
        """One batch: the proposer once per job (a job is one image with its k embodiment rows), then
        the CE-Adapter on every row, each call padded to its bucket. Returns (trace [R], t_init [R],
        rows, bucket)."""
        pad = lambda arrs, b: [np.concatenate([a, np.repeat(a[:1], b - len(a), axis=0)]) if b > len(a) else a  # noqa: E731
                               for a in arrs]
        u = len(jobs)
        firsts = [np.concatenate([j.rows[i][:1] for j in jobs]) for i in range(6)]
        t_init_u = np.asarray(self.propose(*pad(firsts, self.bucket(u))))[:u]
        t_init = np.repeat(t_init_u, [j.n for j in jobs], axis=0)
        images = np.concatenate([j.rows[0] for j in jobs])
        emb = np.concatenate([j.rows[6] for j in jobs])
        n = len(emb)
        b = self.bucket(n)
        trace = np.asarray(self.refine(*pad([images, t_init, emb], b)))[:n]
        return trace, t_init, n, b

    def arriving(self, delta: int) -> None:
        """Request threads announce (+1) and retire (-1) a request they are decoding; the batcher
        waits for more rows only while some are on their way (so a lone request never waits)."""
        with self._arriving_lock:
            self._arriving += delta

    def submit(self, rows: list[np.ndarray]) -> concurrent.futures.Future:
        if self._stop.is_set():
            raise RequestError(503, "server is shutting down")
        n = int(rows[0].shape[0])
        if n > self.max_batch:
            raise RequestError(400, f"embodiments: at most {self.max_batch} per request on this server, got {n}")
        fut: concurrent.futures.Future = concurrent.futures.Future()
        self.q.put(_Job(rows, fut))
        return fut

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        while True:  # fail whatever is left so no handler waits forever
            try:
                job = self.q.get_nowait()
            except queue.Empty:
                break
            job.future.set_exception(RequestError(503, "server is shutting down"))

    def _collect(self) -> list[_Job] | None:
        if self._carry is not None:
            first, self._carry = self._carry, None
        else:
            try:
                first = self.q.get(timeout=0.1)
            except queue.Empty:
                return None
        jobs, n = [first], first.n
        deadline = time.perf_counter() + self.max_wait
        while n < self.max_batch:
            remaining = deadline - time.perf_counter()
            try:
                if remaining > 0 and self._arriving > 0:
                    job = self.q.get(timeout=min(remaining, 5e-4))
                else:
                    job = self.q.get_nowait()
            except queue.Empty:
                if remaining > 0 and self._arriving > 0:
                    continue
                break
            if n + job.n > self.max_batch:
                self._carry = job  # first in the next batch
                break
            jobs.append(job)
            n += job.n
        return jobs

    def _loop(self) -> None:
        while not self._stop.is_set():
            jobs = self._collect()
            if not jobs:
                continue
            t_start = time.perf_counter()
            try:
                trace, t_init, n, b = self.run_rows(jobs)  # padding: copies of the first row, dropped
                infer_ms = (time.perf_counter() - t_start) * 1000.0
                self.stats["batches"] += 1
                self.stats["rows"] += n
                self.stats["requests"] += len(jobs)
                self.stats["max_rows_in_batch"] = max(self.stats["max_rows_in_batch"], n)
                off = 0
                for j in jobs:
                    timing = {"queue_ms": (t_start - j.t_submit) * 1000.0, "infer_ms": infer_ms, "batch_rows": n,
                              "bucket": b}
                    j.future.set_result((trace[off : off + j.n], t_init[off : off + j.n], timing))
                    off += j.n
            except Exception as e:  # noqa: BLE001 - a failed batch fails its requests, not the server
                for j in jobs:
                    if not j.future.done():
                        j.future.set_exception(e)


# --------------------------------------------------------------------------------------------- server
def _parse_list(value: str) -> list[str]:
    return [v for v in (s.strip() for s in value.split(",")) if v]


class TraceService:
    """Request parsing and response building around a MicroBatcher (HTTP-independent; used by tests)."""

    def __init__(self, model, *, max_batch=16, max_wait_ms=2.0, max_image_side=4096, strict_size=False,
                 buckets=None, request_timeout_s: float = 60.0):
        self.model = model
        self.batcher = MicroBatcher(model, max_batch=max_batch, max_wait_ms=max_wait_ms, buckets=buckets)
        self.max_image_side = int(max_image_side)
        self.strict_size = model.cfg.data.image_size if strict_size else None
        self.request_timeout_s = request_timeout_s
        self.t_start = time.time()

    def model_info(self) -> dict:
        cfg = self.model.cfg
        return {"name": cfg.name, "image_size": cfg.data.image_size, "num_waypoints": cfg.data.num_waypoints,
                "embodiments": list(self.model.embodiments), "proposer": self.model.proposer,
                "max_text_len": inference.text_len(self.model)}

    def health(self) -> dict:
        import jax

        dev = jax.devices()[0]
        return {"status": "ok", "model": self.model_info(), "buckets": list(self.batcher.buckets),
                "device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
                "max_batch": self.batcher.max_batch, "stats": dict(self.batcher.stats),
                "uptime_s": round(time.time() - self.t_start, 3)}

    def parse_json(self, body: bytes) -> dict:
        try:
            req = json.loads(body)
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise RequestError(400, f"body: invalid JSON ({e})") from None
        if not isinstance(req, dict):
            raise RequestError(400, "body: expected a JSON object {\"image\": base64, \"instruction\", \"goal_px\", \"embodiments\"}")
        unknown = sorted(set(req) - set(JSON_FIELDS))
        if unknown:
            raise RequestError(400, f"body: unknown field(s) {unknown}; accepted: {list(JSON_FIELDS)}")
        if "image" not in req or req["image"] in (None, ""):
            raise RequestError(400, "image: required (base64-encoded PNG or JPEG)")
        img = req["image"]
        if not isinstance(img, str):
            raise RequestError(400, "image: expected a base64 string of PNG or JPEG bytes")
        if img.startswith("data:"):
            img = img.split(",", 1)[-1]
        try:
            data = base64.b64decode(img, validate=True)
        except (binascii.Error, ValueError):
            raise RequestError(400, "image: not valid base64") from None
        return {"image": data, "instruction": req.get("instruction"), "goal_px": req.get("goal_px"),
                "embodiments": req.get("embodiments")}

    def parse_query(self, body: bytes, query: str) -> dict:
        q = urllib.parse.parse_qs(query, keep_blank_values=True)
        unknown = sorted(set(q) - set(JSON_FIELDS[1:]))
        if unknown:
            raise RequestError(400, f"query: unknown parameter(s) {unknown}; accepted: {list(JSON_FIELDS[1:])}")
        goal = None
        if "goal_px" in q:
            parts = _parse_list(q["goal_px"][-1])
            try:
                goal = [float(v) for v in parts]
            except ValueError:
                raise RequestError(400, f"goal_px: expected 'x,y' pixels, got {q['goal_px'][-1]!r}") from None
        embs = None
        if "embodiments" in q:
            embs = [e for v in q["embodiments"] for e in _parse_list(v)]
        return {"image": body, "instruction": q.get("instruction", [None])[-1], "goal_px": goal, "embodiments": embs}

    def trace(self, req: dict, t0: float) -> dict:
        self.batcher.arriving(+1)
        announced = True
        try:
            rows, info, t_dec = self._prepare(req)
            self.batcher.arriving(-1)
            announced = False
            fut = self.batcher.submit(rows)
        finally:
            if announced:
                self.batcher.arriving(-1)
        try:
            trace, t_init, timing = fut.result(timeout=self.request_timeout_s)
        except concurrent.futures.TimeoutError:
            raise RequestError(503, f"inference did not finish within {self.request_timeout_s} s") from None
        return self._answer(trace, t_init, timing, info, t0, t_dec)

    def _prepare(self, req: dict):
        instruction, goal, embs = req["instruction"], req["goal_px"], req["embodiments"]
        if instruction is not None and not isinstance(instruction, str):
            raise RequestError(400, "instruction: expected a string or null")
        if instruction is not None and len(instruction) > MAX_INSTRUCTION_CHARS:
            raise RequestError(400, f"instruction: longer than {MAX_INSTRUCTION_CHARS} characters")
        if goal is not None:
            if (not isinstance(goal, (list, tuple)) or len(goal) != 2
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in goal)):
                raise RequestError(400, f"goal_px: expected [x, y] pixels (x = column, y = row) or null, got {goal!r}")
        if embs is None:
            embs = list(self.model.embodiments)
        if isinstance(embs, (str, int)):
            embs = [embs]
        if not isinstance(embs, list) or not embs:
            raise RequestError(400, f"embodiments: expected a non-empty list of names or ids from {list(self.model.embodiments)}")
        try:
            ids = list(dict.fromkeys(inference.resolve_embodiment(self.model, e) for e in embs))
        except ValueError as e:
            raise RequestError(400, str(e)) from None
        image = decode_image(req["image"], max_side=self.max_image_side, strict_size=self.strict_size)
        try:
            rows, info = inference.prepare_rows(self.model, [image], [instruction], [goal], ids)
        except ValueError as e:
            raise RequestError(400, str(e)) from None
        return rows, info, time.perf_counter()

    def _answer(self, trace, t_init, timing, info, t0, t_dec) -> dict:
        w, h = info["sizes"][0]
        names = self.model.embodiments
        traces = {}
        for k, e in enumerate(info["embodiment_ids"]):
            name = names[e]
            from ctjax import embodiments as table

            traces[name] = {
                "id": int(e),
                "navitrace_name": table.navitrace_name(name) if name in table.EMBODIMENTS else name,
                "trace": trace[k].tolist(),
                "trace_px": inference.xy_to_px(trace[k], w, h).tolist(),
            }
        t_end = time.perf_counter()
        return {
            "image_size": [w, h],
            "model": {"image_size": self.model.cfg.data.image_size, "proposer": self.model.proposer},
            "t_init": t_init[0].tolist(),
            "t_init_px": inference.xy_to_px(t_init[0], w, h).tolist(),
            "traces": traces,
            "timing": {"decode_ms": (t_dec - t0) * 1000.0, **timing, "total_ms": (t_end - t0) * 1000.0},
        }

    def close(self) -> None:
        self.batcher.close()


def _make_handler(service: TraceService, max_body_bytes: int, verbose: bool):
    class Handler(http.server.BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"
        server_version = "ctjax-serve/1"
        timeout = 30  # seconds a connection may idle or dribble; frees the thread
        disable_nagle_algorithm = True  # TCP_NODELAY: no 40 ms Nagle/delayed-ACK stall per answer

        def log_message(self, fmt, *args):  # quiet unless asked
            if verbose:
                sys.stderr.write("ctjax serve: " + (fmt % args) + "\n")

        def _send(self, status: int, obj: dict, *, close: bool = False) -> None:
            data = json.dumps(obj).encode()
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            if close:
                self.send_header("Connection", "close")
                self.close_connection = True
            if not hasattr(self, "_headers_buffer"):  # HTTP/0.9 request: no headers at all
                self.wfile.write(data)
                return
            self._headers_buffer += [b"\r\n", data]  # headers and body in one write
            self.flush_headers()

        def send_error(self, code, message=None, explain=None):  # protocol-level errors, as JSON too
            self._send(int(code), {"error": message or http.HTTPStatus(code).phrase, "status": int(code)}, close=True)

        def _error(self, status: int, message: str, *, close: bool = False) -> None:
            self._send(status, {"error": message, "status": status}, close=close)

        def do_GET(self):
            path = urllib.parse.urlsplit(self.path).path
            if path in ("/healthz", "/health"):
                self._send(200, service.health())
            elif path == "/v1/trace":
                self._error(405, "use POST for /v1/trace")
            else:
                self._error(404, f"no such endpoint {path!r}; endpoints: GET /healthz, POST /v1/trace")

        def do_POST(self):
            t0 = time.perf_counter()
            try:
                url = urllib.parse.urlsplit(self.path)
                if url.path != "/v1/trace":
                    self._drain_or_close()
                    self._error(404, f"no such endpoint {url.path!r}; endpoints: GET /healthz, POST /v1/trace",
                                close=self.close_connection)
                    return
                body = self._read_body()
                if body is None:
                    return
                ctype = (self.headers.get("Content-Type") or "").split(";")[0].strip().lower()
                if ctype == "application/json":
                    req = service.parse_json(body)
                elif ctype in ("image/png", "image/jpeg", "image/jpg", "application/octet-stream"):
                    req = service.parse_query(body, url.query)
                else:
                    raise RequestError(415, f"Content-Type {ctype or 'missing'!r}: expected application/json "
                                            "(base64 image) or image/png / image/jpeg (raw bytes)")
                self._send(200, service.trace(req, t0))
            except RequestError as e:
                self._error(e.status, e.message)
            except Exception as e:  # noqa: BLE001 - never take the server down
                self._error(500, f"internal error: {type(e).__name__}: {e}")

        def _drain_or_close(self) -> None:
            n = self.headers.get("Content-Length")
            if n and n.isdigit() and int(n) <= max_body_bytes:
                self.rfile.read(int(n))
            else:
                self.close_connection = True

        def _read_body(self) -> bytes | None:
            if self.headers.get("Transfer-Encoding", "").lower() == "chunked":
                self._error(411, "chunked bodies are not supported; send Content-Length", close=True)
                return None
            n = self.headers.get("Content-Length")
            if n is None:
                self._error(411, "Content-Length: required", close=True)
                return None
            if not n.strip().isdigit():
                self._error(400, f"Content-Length: expected a byte count, got {n!r}", close=True)
                return None
            n = int(n)
            if n > max_body_bytes:
                self._error(413, f"body: {n} bytes exceeds the server's limit of {max_body_bytes} bytes", close=True)
                return None
            body = self.rfile.read(n)
            if len(body) != n:
                self._error(400, f"body: expected {n} bytes, got {len(body)}", close=True)
                return None
            return body

    return Handler


class _HTTPServer(http.server.ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    request_queue_size = 128


class CrossTracerServer:
    """The HTTP server: ``with CrossTracerServer(model, port=0) as srv: ... srv.url ...``.

    ``start()`` serves from a background thread; ``serve_forever()`` in the calling one. Port 0 picks
    a free port (see ``.port``). Binds 127.0.0.1 unless ``host`` says otherwise."""

    def __init__(self, model, host: str = "127.0.0.1", port: int = 8000, *, max_batch: int = 16,
                 max_wait_ms: float = 2.0, max_body_bytes: int = 16 << 20, max_image_side: int = 4096,
                 strict_size: bool = False, buckets=None, warmup: bool = True, verbose: bool = False):
        self.service = TraceService(model, max_batch=max_batch, max_wait_ms=max_wait_ms,
                                    max_image_side=max_image_side, strict_size=strict_size, buckets=buckets)
        self.warmup_s = self.service.batcher.warmup() if warmup else 0.0
        try:
            self.httpd = _HTTPServer((host, port), _make_handler(self.service, int(max_body_bytes), verbose))
        except OSError:
            self.service.close()
            raise
        self.host, self.port = self.httpd.server_address[:2]
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}"

    def start(self) -> CrossTracerServer:
        self._thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.05},
                                        name="ctjax-http", daemon=True)
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        self.httpd.serve_forever(poll_interval=0.2)

    def shutdown(self) -> None:
        if self._thread is not None:
            self.httpd.shutdown()
            self._thread.join(timeout=5)
            self._thread = None
        self.httpd.server_close()
        self.service.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.shutdown()


# ------------------------------------------------------------------------------------------------ CLI
def add_arguments(p) -> None:
    p.add_argument("run", help="a run directory (with model/) or a model directory")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default: localhost only)")
    p.add_argument("--port", type=int, default=8000, help="port (0 = any free port, printed at start)")
    p.add_argument("--max-batch", type=int, default=16, help="most rows (image x embodiment) in one device call")
    p.add_argument("--max-wait-ms", type=float, default=2.0, help="how long a batch waits for more requests")
    p.add_argument("--max-body-mb", type=float, default=16.0, help="largest request body accepted")
    p.add_argument("--max-image-side", type=int, default=4096, help="largest image width/height accepted")
    p.add_argument("--strict-size", action="store_true", help="accept only images of exactly the model size")
    p.add_argument("--no-warmup", action="store_true", help="do not compile the batch buckets at start")
    p.add_argument("--verbose", action="store_true", help="log every request to stderr")


def run(args) -> int:
    from ctjax import export

    model = export.load_model(args.run)
    try:
        is_loopback = ipaddress.ip_address(args.host).is_loopback
    except ValueError:
        is_loopback = args.host == "localhost"
    if not is_loopback:
        print(f"ctjax serve: WARNING binding {args.host}: reachable from other machines, no authentication",
              file=sys.stderr)
    srv = CrossTracerServer(model, args.host, args.port, max_batch=args.max_batch, max_wait_ms=args.max_wait_ms,
                            max_body_bytes=int(args.max_body_mb * (1 << 20)), max_image_side=args.max_image_side,
                            strict_size=args.strict_size, warmup=not args.no_warmup, verbose=args.verbose)
    print(f"ctjax serve: {Path(model.model_dir or args.run)} ({model.proposer} proposer), buckets "
          f"{list(srv.service.batcher.buckets)} compiled in {srv.warmup_s:.1f} s", flush=True)
    print(f"ctjax serve: listening on {srv.url}", flush=True)

    def stop(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    try:
        srv.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        srv.httpd.server_close()
        srv.service.close()
    return 0
