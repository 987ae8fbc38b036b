"""HTTP inference server for robot-side clients (the paper's deployment: robots send camera frames over
WiFi, a workstation GPU returns traces): the service (routes, request fields, image decoding, model
calls, answers) and its start-up. Standard library only, in three modules:

  ``ctjax.deploy.httpio``   the strict HTTP/1.1 reader, every HTTP limit (``Limits``), connection accounting
  ``ctjax.deploy.batcher``  the micro-batcher (``MicroBatcher``): one thread, bucketed jitted calls
  ``ctjax.deploy.serve``    this module: ``TraceService``, ``CrossTracerServer``, ``make_server`` + ``serve_until_stopped``
                             (``ctjax serve``, which prints ``exposure_warning`` and ``startup_lines``)

    ctjax serve RUN --host 127.0.0.1 --port 8000 [--max-batch 16] [--max-wait-ms 2] [--max-body-mb 16]
                    [--max-connections 32] [--max-decodes 4] [--header-timeout-s 10]
                    [--request-timeout-s 30] [--idle-timeout-s 15]

Endpoints
  GET  /healthz    {"status": "ok", "model": {...}, "stats": {...}}   (also HEAD, and /health)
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

Errors. Every malformed request gets a 4xx JSON answer ``{"error": "...", "status": code}`` with
``Connection: close``, and the connection is then closed (after a short lingering read, so the client
gets the answer): 400 unparsable request line, header or body, duplicate or conflicting Content-Length,
Content-Length together with Transfer-Encoding, missing or repeated Host, bare LF line ends, obsolete
line folding, control characters, JSON nested too deeply, integers over 18 digits, NaN/Infinity/1e400,
out-of-range or unknown values; 404 unknown path; 405 wrong or unknown method (with ``Allow``); 408 a
request not complete in time; 411 no Content-Length / chunked body; 413 body over the limit (refused
from Content-Length, before it is read); 414 request line over 8 KiB; 415 content type; 417 an Expect
other than 100-continue; 422 image of the wrong size; 431 more than 64 header fields or 32 KiB of
headers. 5xx means the server's side: 503 when ``--max-connections`` connections are open (the next
is answered 503 and closed at once), when one peer address holds ``--max-connections-per-client`` of
them, or no decode slot frees up within the request's time, 500 only for a bug (answered, logged, the
server stays up). HTTP/1.0 and 1.1 only; no chunked bodies. Fairness between clients (a reserve of
slots for new peers, stalled connections reclaimed for them): ``httpio.HTTPServer`` and docs/serving.md.

Limits. HTTP (bytes, times, connections): ``Limits`` in ``ctjax.deploy.httpio`` (its docstring; CLI
flags above). A request's fields: ``MAX_INSTRUCTION_CHARS``, ``MAX_EMBODIMENTS``, ``MAX_INT_DIGITS`` and
``max_image_side`` here. Memory: at most ``max_connections`` bodies of at most ``max_body_bytes`` are
held, and at most ``max_decodes`` requests are parsed/decoded at once (JSON text, base64, PNG/JPEG pixels
up to ``max_image_side`` a side), so the request memory is bounded by about ``max_connections * max_body
+ max_decodes * (3 * max_body + 6 * max_image_side**2)`` bytes (OpenCV's PNG decode holds about two
full-size copies of the pixels): 32 * 16 MiB + 4 * (48 MiB + 96 MiB) = 1.1 GiB with the defaults.
Measured (docs/benchmarks_serve.md): 16 concurrent 4096x4096 PNGs raise the server's peak RSS by 0.42 GB
with 4 decode slots, 1.21 GB with 16.

Micro-batching (``ctjax.deploy.batcher``): rows of concurrent requests share one padded, bucketed device
call; rows are independent (GroupNorm/LayerNorm are per sample), so batching never changes a result.
"""

from __future__ import annotations

import base64
import binascii
import concurrent.futures
import dataclasses
import ipaddress
import json
import math
import signal
import threading
import time
import urllib.parse
from pathlib import Path

import cv2
import jax
import numpy as np

from ctjax import conventions
from ctjax import embodiments as emb_table
from ctjax.deploy import export, httpio, inference
from ctjax.deploy.batcher import MicroBatcher, default_buckets
from ctjax.deploy.httpio import MAX_BODY_MB, MAX_CONNECTIONS, Limits, RequestError

#: the names this module has always offered, whichever of the three modules defines them
__all__ = ["CrossTracerServer", "JSON_FIELDS", "Limits", "MAX_BATCH", "MAX_BODY_MB", "MAX_CONNECTIONS",
           "MAX_EMBODIMENTS", "MAX_IMAGE_SIDE", "MAX_INSTRUCTION_CHARS", "MAX_INT_DIGITS", "MicroBatcher",
           "RequestError", "TraceService", "decode_image", "default_buckets", "image_dims", "serve"]

JSON_FIELDS = ("image", "instruction", "goal_px", "embodiments")
MAX_INSTRUCTION_CHARS = 2000
MAX_EMBODIMENTS = 64  # entries in one request's list (duplicates included)
MAX_INT_DIGITS = 18  # JSON integers longer than this are refused (no 4,300-digit conversions)
#: upper bounds of the service's settings (``ctjax serve`` flags; docs/serving.md); the HTTP ones
#: (``MAX_CONNECTIONS``, ``MAX_BODY_MB``) are httpio's
MAX_IMAGE_SIDE = 16384
MAX_BATCH = 1024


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
    _, w, h = image_dims(data)
    if w < 1 or h < 1:
        raise RequestError(422, f"image: empty ({w}x{h})")
    if w > max_side or h > max_side:
        raise RequestError(422, f"image: {w}x{h} exceeds the server's limit of {max_side} pixels a side")
    if strict_size is not None and (w, h) != (strict_size, strict_size):
        raise RequestError(422, f"image: expected {strict_size}x{strict_size} (server runs with --strict-size), got {w}x{h}")
    try:
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    except cv2.error:
        bgr = None
    if bgr is None:
        raise RequestError(400, "image: could not be decoded (corrupt PNG/JPEG data)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB, dst=bgr)  # in place: one full-size copy of the pixels, not two


# --------------------------------------------------------------------------------------------- server
def _parse_list(value: str) -> list[str]:
    return [v for v in (s.strip() for s in value.split(",")) if v]


def _json_int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_INT_DIGITS:
        raise RequestError(400, f"body: integer {text[:20]}... has more than {MAX_INT_DIGITS} digits")
    return int(text)


def _json_float(text: str) -> float:
    v = float(text)
    if not math.isfinite(v):
        raise RequestError(400, f"body: number {text[:40]} is out of range (not a finite float64)")
    return v


def _json_constant(text: str):
    raise RequestError(400, f"body: {text} is not a JSON number (expected finite numbers)")


class TraceService:
    """Request parsing and response building around a MicroBatcher (HTTP-independent; used by tests).
    Served over HTTP by ``httpio.HTTPServer`` through ``routes``, ``endpoints`` and ``respond``."""

    routes = {"/healthz": ("GET", "HEAD"), "/health": ("GET", "HEAD"), "/v1/trace": ("POST",)}
    endpoints = ("GET /healthz", "POST /v1/trace")

    def __init__(self, model, *, max_batch=16, max_wait_ms=2.0, max_image_side=4096, strict_size=False,
                 buckets=None, request_timeout_s: float = 60.0, max_decodes: int = 4):
        if int(max_decodes) < 1:
            raise ValueError(f"max_decodes: expected a positive count, got {max_decodes!r}")
        if isinstance(max_image_side, bool) or not 1 <= int(max_image_side) <= MAX_IMAGE_SIDE:
            raise ValueError(f"max_image_side: expected an integer in 1..{MAX_IMAGE_SIDE}, got {max_image_side!r}")
        if isinstance(max_batch, bool) or not 1 <= int(max_batch) <= MAX_BATCH:
            raise ValueError(f"max_batch: expected an integer in 1..{MAX_BATCH}, got {max_batch!r}")
        self.model = model
        self.batcher = MicroBatcher(model, max_batch=max_batch, max_wait_ms=max_wait_ms, buckets=buckets)
        self.max_image_side = int(max_image_side)
        self.strict_size = inference.image_size(model) if strict_size else None
        self.request_timeout_s = request_timeout_s
        self.max_decodes = int(max_decodes)
        self.decode_slots = threading.BoundedSemaphore(self.max_decodes)
        self.decode_stats = {"active": 0, "max_active": 0}
        self._decode_lock = threading.Lock()
        self.t_start = time.time()

    def model_info(self) -> dict:
        cfg = self.model.cfg
        return {"name": cfg.name, "image_size": inference.image_size(self.model), "num_waypoints": cfg.data.num_waypoints,
                "embodiments": list(self.model.embodiments), "proposer": self.model.proposer,
                "max_text_len": inference.text_len(self.model)}

    def health(self) -> dict:
        dev = jax.devices()[0]
        return {"status": "ok", "model": self.model_info(), "buckets": list(self.batcher.buckets),
                "device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
                "max_batch": self.batcher.max_batch, "stats": dict(self.batcher.stats),
                "uptime_s": round(time.time() - self.t_start, 3)}

    def respond(self, method: str, path: str, query: str, header, body: bytes, t0: float, deadline: float) -> dict:
        """A request routed by the HTTP side (``httpio.Service``): GET/HEAD the health, POST one trace;
        a bug in the trace path answers 500 (the server stays up)."""
        if method in ("GET", "HEAD"):
            return self.health()
        ctype = (header("content-type") or "").split(";")[0].strip().lower()
        try:
            return self.handle(body, ctype, query, t0, deadline)
        except RequestError:
            raise
        except Exception as e:  # noqa: BLE001 - a bug answers 500 and closes; the server stays up
            raise RequestError(500, f"internal error: {type(e).__name__}: {str(e)[:300]}") from None

    def parse_json(self, body: bytes) -> dict:
        try:
            req = json.loads(body.decode("utf-8"), parse_int=_json_int, parse_float=_json_float,
                             parse_constant=_json_constant)
        except UnicodeDecodeError as e:
            raise RequestError(400, f"body: not UTF-8 ({e.reason} at byte {e.start})") from None
        except json.JSONDecodeError as e:
            raise RequestError(400, f"body: invalid JSON ({e})") from None
        except RecursionError:
            raise RequestError(400, "body: JSON nested too deeply (expected a flat object)") from None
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
        try:
            q = urllib.parse.parse_qs(query, keep_blank_values=True, max_num_fields=16)
        except ValueError:
            raise RequestError(400, "query: more than 16 parameters") from None
        unknown = sorted(set(q) - set(JSON_FIELDS[1:]))
        if unknown:
            raise RequestError(400, f"query: unknown parameter(s) {unknown}; accepted: {list(JSON_FIELDS[1:])}")
        goal = None
        if "goal_px" in q:
            parts = _parse_list(q["goal_px"][-1])
            try:
                goal = [float(v) for v in parts]
            except ValueError:
                raise RequestError(400, f"goal_px: expected 'x,y' pixels, got {q['goal_px'][-1][:100]!r}") from None
        embs = None
        if "embodiments" in q:
            embs = [e for v in q["embodiments"] for e in _parse_list(v)]
        return {"image": body, "instruction": q.get("instruction", [None])[-1], "goal_px": goal, "embodiments": embs}

    def handle(self, body: bytes, ctype: str, query: str, t0: float, deadline: float | None = None) -> dict:
        """One POST /v1/trace: parse and decode (in one of ``max_decodes`` slots, waited for until
        ``deadline``, a ``time.monotonic()`` value), infer, answer."""
        if ctype not in ("application/json", "image/png", "image/jpeg", "image/jpg", "application/octet-stream"):
            raise RequestError(415, f"Content-Type {ctype[:60] or 'missing'!r}: expected application/json "
                                    "(base64 image) or image/png / image/jpeg (raw bytes)")
        wait = None if deadline is None else max(0.0, deadline - time.monotonic())
        if not self.decode_slots.acquire(timeout=wait):
            raise RequestError(503, f"server busy: {self.max_decodes} requests decoding; retry later")

        def decode():
            with self._decode_lock:
                self.decode_stats["active"] += 1
                self.decode_stats["max_active"] = max(self.decode_stats["max_active"], self.decode_stats["active"])
            try:
                req = self.parse_json(body) if ctype == "application/json" else self.parse_query(body, query)
                return self._prepare(req)
            finally:
                with self._decode_lock:
                    self.decode_stats["active"] -= 1
                self.decode_slots.release()

        return self._submit(decode, t0)

    def trace(self, req: dict, t0: float) -> dict:
        """A parsed request (``parse_json`` / ``parse_query``) -> the answer (no decode slot; for callers
        that are not the HTTP server)."""
        return self._submit(lambda: self._prepare(req), t0)

    def _submit(self, prepare, t0: float) -> dict:
        """Announce a request to the batcher while ``prepare()`` decodes it into (rows, info, t_dec), so a
        batch being collected waits for it; retire it (also when ``prepare`` raises), submit its rows and
        wait for the answer."""
        self.batcher.arriving(+1)
        try:
            rows, info, t_dec = prepare()
        finally:
            self.batcher.arriving(-1)
        fut = self.batcher.submit(rows)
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
        if instruction is not None:
            try:
                instruction.encode("utf-8")
            except UnicodeEncodeError:
                raise RequestError(400, "instruction: not valid Unicode text (lone surrogate)") from None
        if goal is not None:
            if (not isinstance(goal, (list, tuple)) or len(goal) != 2
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in goal)):
                raise RequestError(400, f"goal_px: expected [x, y] pixels (x = column, y = row) or null, got {str(goal)[:100]}")
            try:
                goal = [float(v) for v in goal]
            except OverflowError:
                goal = [math.inf]
            if not all(math.isfinite(v) for v in goal):
                raise RequestError(400, f"goal_px: expected finite [x, y] pixels, got {str(req['goal_px'])[:100]}")
        if embs is None:
            embs = list(self.model.embodiments)
        if isinstance(embs, (str, int)) and not isinstance(embs, bool):
            embs = [embs]
        if not isinstance(embs, list) or not embs or len(embs) > MAX_EMBODIMENTS:
            raise RequestError(400, f"embodiments: expected a non-empty list (at most {MAX_EMBODIMENTS}) of names or ids "
                                    f"from {list(self.model.embodiments)}")
        if not all((isinstance(e, str) and len(e) <= 64) or (isinstance(e, int) and not isinstance(e, bool))
                   for e in embs):
            raise RequestError(400, f"embodiments: expected names or ids from {list(self.model.embodiments)}, got "
                                    f"{str(embs)[:100]}")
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
            traces[name] = {
                "id": int(e),
                "navitrace_name": emb_table.navitrace_name(name) if name in emb_table.EMBODIMENTS else name,
                "trace": trace[k].tolist(),
                "trace_px": conventions.xy_to_px(trace[k], w, h).astype(np.float32).tolist(),
            }
        t_end = time.perf_counter()
        return {
            "image_size": [w, h],
            "model": {"image_size": inference.image_size(self.model), "proposer": self.model.proposer},
            "t_init": t_init[0].tolist(),
            "t_init_px": conventions.xy_to_px(t_init[0], w, h).astype(np.float32).tolist(),
            "traces": traces,
            "timing": {"decode_ms": (t_dec - t0) * 1000.0, **timing, "total_ms": (t_end - t0) * 1000.0},
        }

    def close(self) -> None:
        self.batcher.close()


class CrossTracerServer:
    """The HTTP server: ``with CrossTracerServer(model, port=0) as srv: ... srv.url ...``.

    ``start()`` serves from a background thread; ``serve_forever()`` in the calling one. Port 0 picks
    a free port (see ``.port``). Binds 127.0.0.1 unless ``host`` says otherwise."""

    def __init__(self, model, host: str = "127.0.0.1", port: int = 8000, *, max_batch: int = 16,
                 max_wait_ms: float = 2.0, max_body_bytes: int = 16 << 20, max_image_side: int = 4096,
                 strict_size: bool = False, buckets=None, warmup: bool = True, verbose: bool = False,
                 limits: Limits | None = None, **limit_changes):
        limits = dataclasses.replace(limits or Limits(), max_body_bytes=int(max_body_bytes), **limit_changes)
        self.limits = limits
        self.service = TraceService(model, max_batch=max_batch, max_wait_ms=max_wait_ms,
                                    max_image_side=max_image_side, strict_size=strict_size, buckets=buckets,
                                    max_decodes=limits.max_decodes)
        self.warmup_s = self.service.batcher.warmup() if warmup else 0.0
        try:
            self.httpd = httpio.HTTPServer((host, port), self.service, limits, verbose)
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
        self.httpd.close_connections()
        self.service.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.shutdown()


# --------------------------------------------------------------------------------------- entry point
def exposure_warning(host: str) -> str | None:
    """What to warn of before binding ``host``: None for a loopback address, else that the server is
    reachable from other machines without authentication."""
    try:
        is_loopback = ipaddress.ip_address(host).is_loopback
    except ValueError:
        is_loopback = host == "localhost"
    return None if is_loopback else f"WARNING binding {host}: reachable from other machines, no authentication"


def make_server(run_dir, *, host: str = "127.0.0.1", port: int = 8000, max_batch: int = 16,
                max_wait_ms: float = 2.0, max_image_side: int = 4096, strict_size: bool = False,
                warmup: bool = True, verbose: bool = False, limits: Limits | None = None) -> CrossTracerServer:
    """The server of the model of ``run_dir`` (a run or model directory), bound and warmed up, not yet
    serving (``ctjax serve``: then ``serve_until_stopped``)."""
    limits = Limits() if limits is None else limits
    model = export.load_model(run_dir)
    return CrossTracerServer(model, host, port, max_batch=max_batch, max_wait_ms=max_wait_ms,
                             max_body_bytes=limits.max_body_bytes, max_image_side=max_image_side,
                             strict_size=strict_size, warmup=warmup, verbose=verbose, limits=limits)


def startup_lines(srv: CrossTracerServer, run_dir) -> list[str]:
    """What ``ctjax serve`` says once listening: the model, its compiled buckets and the URL."""
    model = srv.service.model
    return [f"{Path(model.model_dir or run_dir)} ({model.proposer} proposer), buckets "
            f"{list(srv.service.batcher.buckets)} compiled in {srv.warmup_s:.1f} s",
            f"listening on {srv.url}"]


def serve_until_stopped(srv: CrossTracerServer) -> None:
    """Serve until SIGTERM or Ctrl-C, then close the socket, the connections and the service."""

    def stop(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    try:
        srv.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        srv.httpd.server_close()
        srv.httpd.close_connections()
        srv.service.close()
