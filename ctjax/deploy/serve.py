"""HTTP inference server for robot-side clients (the paper's deployment: robots send camera frames over
WiFi, a workstation GPU returns traces). Standard library only: a strict HTTP/1.1 reader of its own on
``socketserver`` threads (``http.server`` parses leniently and bounds no total request time, see below).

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
is answered 503 and closed at once) or no decode slot frees up within the request's time, 500 only for
a bug (answered, logged, the server stays up). HTTP/1.0 and 1.1 only; no chunked bodies.

Limits (``Limits``; CLI flags above). Time: a request's headers must arrive within
``header_timeout_s`` of its first byte and its body within ``request_timeout_s`` of it (every read waits
only for what is left of that deadline, so a client dribbling a byte at a time is cut off on time); a
kept-alive connection waits ``idle_timeout_s`` for its next request. Memory: at most
``max_connections`` bodies of at most ``max_body_bytes`` are held, and at most ``max_decodes`` requests
are parsed/decoded at once (JSON text, base64, PNG/JPEG pixels up to ``max_image_side`` a side), so the
request memory is bounded by about ``max_connections * max_body + max_decodes * (3 * max_body + 6 *
max_image_side**2)`` bytes (OpenCV's PNG decode holds about two full-size copies of the pixels):
32 * 16 MiB + 4 * (48 MiB + 96 MiB) = 1.1 GiB with the defaults. Measured (docs/benchmarks_serve.md):
16 concurrent 4096x4096 PNGs raise the server's peak RSS by 0.42 GB with 4 decode slots, 1.21 GB with 16.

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
import dataclasses
import http
import ipaddress
import json
import math
import queue
import re
import signal
import socket
import socketserver
import sys
import threading
import time
import urllib.parse
from pathlib import Path

import cv2
import jax
import numpy as np

from ctjax import conventions
from ctjax import embodiments as emb_table
from ctjax.deploy import export, inference

JSON_FIELDS = ("image", "instruction", "goal_px", "embodiments")
MAX_INSTRUCTION_CHARS = 2000
MAX_EMBODIMENTS = 64  # entries in one request's list (duplicates included)
MAX_INT_DIGITS = 18  # JSON integers longer than this are refused (no 4,300-digit conversions)


class RequestError(Exception):
    """A client error: HTTP status and message."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status
        self.message = message
        self.allow: tuple[str, ...] = ()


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
        s, lt = inference.image_size(self.model), inference.text_len(self.model)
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
    """Request parsing and response building around a MicroBatcher (HTTP-independent; used by tests)."""

    def __init__(self, model, *, max_batch=16, max_wait_ms=2.0, max_image_side=4096, strict_size=False,
                 buckets=None, request_timeout_s: float = 60.0, max_decodes: int = 4):
        if int(max_decodes) < 1:
            raise ValueError(f"max_decodes: expected a positive count, got {max_decodes!r}")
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


@dataclasses.dataclass(frozen=True)
class Limits:
    """What one client may cost the server. Memory bound (see docs/benchmarks_serve.md): request bodies
    held at once <= ``max_connections * max_body_bytes``; decoding (JSON, base64, PNG/JPEG, resize) runs
    in at most ``max_decodes`` threads at once, each holding at most about ``3 * max_body_bytes`` of text
    and bytes plus ``6 * max_image_side**2`` bytes of decoded pixels (two full-size copies, measured)."""

    max_body_bytes: int = 16 << 20
    max_request_line: int = 8192  # 414 beyond
    max_header_bytes: int = 32 << 10  # 431 beyond (all header lines together)
    max_headers: int = 64  # 431 beyond
    header_timeout_s: float = 10.0  # first byte of a request -> end of its headers (408)
    request_timeout_s: float = 30.0  # first byte of a request -> end of its body: headers + body (408)
    idle_timeout_s: float = 15.0  # a kept-alive connection waiting for its next request (closed quietly)
    write_timeout_s: float = 10.0  # a client that does not read its answer
    max_connections: int = 32  # open connections; the next one gets 503 and is closed
    max_decodes: int = 4  # concurrent request decodes; a request waits (within its deadline) for a slot

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0):
                raise ValueError(f"{f.name}: expected a positive number, got {v!r}")


_TOKEN = re.compile(rb"[!#$%&'*+\-.^_`|~0-9A-Za-z]+")
_BAD_VALUE = re.compile(rb"[\x00-\x08\x0a-\x1f\x7f]")
_BARE_LF = re.compile(rb"(?<!\r)\n")
_METHODS = ("GET", "HEAD", "POST")
_ROUTES = {"/healthz": ("GET", "HEAD"), "/health": ("GET", "HEAD"), "/v1/trace": ("POST",)}


class _Closed(Exception):
    """The peer went away (or the connection must end without an answer)."""


class _Connection:
    """One client connection: strict HTTP/1.1 parsing with per-request deadlines (standard library)."""

    def __init__(self, sock: socket.socket, service: TraceService, limits: Limits, verbose: bool, peer):
        self.sock, self.service, self.limits, self.verbose, self.peer = sock, service, limits, verbose, peer
        self.buf = bytearray()

    # ------------------------------------------------------------------------------------ reading
    def _recv(self, deadline: float, what: str) -> None:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise RequestError(408, f"{what}: not complete within the server's time limit")
        self.sock.settimeout(remaining)
        try:
            chunk = self.sock.recv(65536)
        except TimeoutError:
            raise RequestError(408, f"{what}: not complete within the server's time limit") from None
        except OSError:
            raise _Closed from None
        if not chunk:
            raise _Closed
        self.buf += chunk

    def _read_head(self, first: bool) -> tuple[bytes, float]:
        """The head of the next request (without its final CRLF CRLF) and its start time."""
        lim = self.limits
        start = time.monotonic()
        idle_deadline = start + (lim.header_timeout_s if first else lim.idle_timeout_s)
        while not self.buf:  # nothing of this request yet
            try:
                self._recv(idle_deadline, "request")
            except RequestError:
                if first:
                    raise RequestError(408, "request: no request line within the server's time limit") from None
                raise _Closed from None  # a kept-alive connection left idle: close quietly
        start = time.monotonic()
        deadline = start + lim.header_timeout_s
        while True:
            while self.buf[:2] == b"\r\n":  # empty lines before a request line are ignored (RFC 9112 2.2)
                del self.buf[:2]
            end = self.buf.find(b"\r\n\r\n")
            if end >= 0:
                head = bytes(self.buf[:end])
                del self.buf[: end + 4]
                return head, start
            if _BARE_LF.search(self.buf):
                raise RequestError(400, "request: lines must end in CRLF (bare LF found)")
            line_end = self.buf.find(b"\r\n")
            if (line_end < 0 and len(self.buf) > lim.max_request_line) or line_end > lim.max_request_line:
                raise RequestError(414, f"request line: longer than {lim.max_request_line} bytes")
            if len(self.buf) > lim.max_request_line + lim.max_header_bytes:
                raise RequestError(431, f"headers: more than {lim.max_header_bytes} bytes")
            try:
                self._recv(deadline, "request headers")
            except _Closed:
                if self.buf.strip():
                    raise RequestError(400, "request: connection closed before the headers ended") from None
                raise

    def _read_body(self, n: int, deadline: float) -> bytes:
        while len(self.buf) < n:
            try:
                self._recv(deadline, f"body ({len(self.buf)} of {n} bytes received)")
            except _Closed:
                raise RequestError(400, f"body: expected {n} bytes (Content-Length), got {len(self.buf)} before the "
                                        "connection closed") from None
        body = bytes(self.buf[:n])
        del self.buf[:n]
        return body

    # ------------------------------------------------------------------------------------ parsing
    def _parse_head(self, head: bytes):
        lim = self.limits
        if b"\r" in head.replace(b"\r\n", b"") or b"\n" in head.replace(b"\r\n", b""):
            raise RequestError(400, "request: lines must end in CRLF (bare CR or LF found)")
        lines = head.split(b"\r\n")
        rl = lines[0]
        if len(rl) > lim.max_request_line:
            raise RequestError(414, f"request line: longer than {lim.max_request_line} bytes")
        parts = rl.split(b" ")
        if len(parts) != 3 or not all(parts):
            raise RequestError(400, f"request line: expected 'METHOD /path HTTP/1.1', got {rl[:100]!r}")
        method_b, target_b, version_b = parts
        if not _TOKEN.fullmatch(method_b):
            raise RequestError(400, f"request line: method {method_b[:40]!r} is not a token")
        if version_b not in (b"HTTP/1.1", b"HTTP/1.0"):
            raise RequestError(400, f"request line: expected HTTP/1.1 or HTTP/1.0, got {version_b[:40]!r}")
        if not target_b.startswith(b"/") or not all(0x21 <= c <= 0x7E for c in target_b):
            raise RequestError(400, f"request line: expected an origin-form target ('/path?query', visible ASCII), "
                                    f"got {target_b[:100]!r}")
        if len(lines) - 1 > lim.max_headers:
            raise RequestError(431, f"headers: more than {lim.max_headers} fields")
        if sum(len(x) + 2 for x in lines[1:]) > lim.max_header_bytes:
            raise RequestError(431, f"headers: more than {lim.max_header_bytes} bytes")
        headers: dict[str, list[str]] = {}
        for line in lines[1:]:
            if line[:1] in (b" ", b"\t"):
                raise RequestError(400, "headers: obsolete line folding (a line starting with whitespace)")
            name, sep, value = line.partition(b":")
            if not sep or not _TOKEN.fullmatch(name):
                raise RequestError(400, f"headers: expected 'Name: value', got {line[:100]!r}")
            value = value.strip(b" \t")
            if _BAD_VALUE.search(value):
                raise RequestError(400, f"headers: control character in the value of {name.decode()!r}")
            headers.setdefault(name.decode("ascii").lower(), []).append(value.decode("latin-1"))
        return method_b.decode(), target_b.decode(), version_b.decode(), headers

    @staticmethod
    def _one(headers: dict, name: str) -> str | None:
        v = headers.get(name)
        if v is None:
            return None
        if len(v) > 1:
            raise RequestError(400, f"{name}: given {len(v)} times; expected once")
        return v[0]

    # ------------------------------------------------------------------------------------ writing
    def _send(self, status: int, obj: dict | None, *, close: bool, head_only: bool = False, extra=()) -> None:
        data = b"" if obj is None else json.dumps(obj).encode()
        lines = [f"HTTP/1.1 {status} {http.HTTPStatus(status).phrase}", "Server: ctjax-serve/2",
                 "Content-Type: application/json", f"Content-Length: {len(data)}", *extra]
        if close:
            lines.append("Connection: close")
        out = ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1") + (b"" if head_only else data)
        self.sock.settimeout(self.limits.write_timeout_s)
        try:
            self.sock.sendall(out)
        except OSError:
            raise _Closed from None

    def _error(self, e: RequestError, head_only: bool = False) -> None:
        extra = [f"Allow: {', '.join(e.allow)}"] if getattr(e, "allow", None) else []
        self._send(e.status, {"error": e.message, "status": e.status}, close=True, head_only=head_only, extra=extra)

    def _log(self, msg: str) -> None:
        if self.verbose:
            sys.stderr.write(f"ctjax serve: {self.peer[0]} {msg}\n")

    # ------------------------------------------------------------------------------------ one request
    def serve(self) -> None:
        first = True
        while True:
            head_only = False
            try:
                head, start = self._read_head(first)
                first = False
                method, target, version, headers = self._parse_head(head)
                head_only = method == "HEAD"
                close = self._handle(method, target, version, headers, start)
            except RequestError as e:
                self._log(f"-> {e.status} {e.message}")
                try:
                    self._error(e, head_only)
                except _Closed:
                    pass
                return  # after an error the connection is closed (the caller lingers, then closes)
            except _Closed:
                return
            if close:
                return

    def _handle(self, method, target, version, headers, start) -> bool:
        """Answer one parsed request; returns True when the connection is to be closed afterwards."""
        lim = self.limits
        t0 = time.perf_counter()
        if self._one(headers, "host") is None and version == "HTTP/1.1":  # repeated Host: 400 in _one
            raise RequestError(400, "Host: required in HTTP/1.1 requests")
        conn_tokens = {t.strip().lower() for v in headers.get("connection", []) for t in v.split(",")}
        close = version == "HTTP/1.0" or "close" in conn_tokens
        te = headers.get("transfer-encoding")
        cl = headers.get("content-length")
        if te is not None and cl is not None:
            raise RequestError(400, "Transfer-Encoding and Content-Length: both given; send only Content-Length")
        if te is not None:
            raise RequestError(411, "Transfer-Encoding: not supported (no chunked bodies); send Content-Length")
        n = None
        if cl is not None:
            if len(cl) > 1:
                raise RequestError(400, f"Content-Length: given {len(cl)} times; expected once")
            if not re.fullmatch(r"[0-9]{1,40}", cl[0]):
                raise RequestError(400, f"Content-Length: expected a byte count (digits only), got {cl[0][:40]!r}")
            n = int(cl[0])
        if method not in _METHODS:
            e = RequestError(405, f"method {method[:40]!r}: not allowed; use GET /healthz or POST /v1/trace")
            e.allow = _METHODS
            raise e
        url = urllib.parse.urlsplit(target)
        allowed = _ROUTES.get(url.path)
        if allowed is None:
            raise RequestError(404, f"no such endpoint {url.path[:200]!r}; endpoints: GET /healthz, POST /v1/trace")
        if method not in allowed:
            e = RequestError(405, f"{method} {url.path}: not allowed; use {' or '.join(allowed)}")
            e.allow = allowed
            raise e
        expect = self._one(headers, "expect")
        if expect is not None and expect.lower() != "100-continue":
            raise RequestError(417, f"Expect: only '100-continue' is supported, got {expect[:40]!r}")
        if method == "POST" and n is None:
            raise RequestError(411, "Content-Length: required")
        if n is not None and n > lim.max_body_bytes:
            raise RequestError(413, f"body: {n} bytes exceeds the server's limit of {lim.max_body_bytes} bytes")
        deadline = start + lim.request_timeout_s
        if n:
            if expect is not None:
                self._continue()
            body = self._read_body(n, deadline)
        else:
            body = b""
        if method in ("GET", "HEAD"):
            self._send(200, self.service.health(), close=close, head_only=method == "HEAD")
            self._log(f"{method} {url.path} -> 200")
            return close
        ctype = (self._one(headers, "content-type") or "").split(";")[0].strip().lower()
        try:
            answer = self.service.handle(body, ctype, url.query, t0, deadline)
        except RequestError:
            raise
        except Exception as e:  # noqa: BLE001 - a bug answers 500 and closes; the server stays up
            raise RequestError(500, f"internal error: {type(e).__name__}: {str(e)[:300]}") from None
        self._send(200, answer, close=close)
        self._log(f"POST {url.path} -> 200")
        return close

    def _continue(self) -> None:
        self.sock.settimeout(self.limits.write_timeout_s)
        try:
            self.sock.sendall(b"HTTP/1.1 100 Continue\r\n\r\n")
        except OSError:
            raise _Closed from None


class _HTTPServer(socketserver.ThreadingTCPServer):
    """Accepts connections (at most ``limits.max_connections`` open; the next gets 503 and is closed) and
    serves each in its own daemon thread with ``_Connection``."""

    daemon_threads = True
    allow_reuse_address = True
    block_on_close = False
    request_queue_size = 128

    def __init__(self, address, service: TraceService, limits: Limits, verbose: bool):
        self.service, self.limits, self.verbose = service, limits, verbose
        self.slots = threading.BoundedSemaphore(limits.max_connections)
        self.active: set[socket.socket] = set()
        self.active_lock = threading.Lock()
        self.stats = {"connections": 0, "refused_busy": 0, "errors": 0}
        super().__init__(address, socketserver.BaseRequestHandler)

    def process_request(self, request, client_address):
        if not self.slots.acquire(blocking=False):
            self.stats["refused_busy"] += 1
            body = json.dumps({"error": f"server busy: {self.limits.max_connections} connections open; retry later",
                               "status": 503}).encode()
            try:
                request.settimeout(1.0)
                request.sendall(b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\n"
                                b"Retry-After: 1\r\nConnection: close\r\nContent-Length: "
                                + str(len(body)).encode() + b"\r\n\r\n" + body)
            except OSError:
                pass
            self.shutdown_request(request)
            return
        self.stats["connections"] += 1
        try:
            super().process_request(request, client_address)
        except Exception:
            self.slots.release()
            raise

    def process_request_thread(self, request, client_address):
        with self.active_lock:
            self.active.add(request)
        try:
            request.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # no Nagle/delayed-ACK stall
            _Connection(request, self.service, self.limits, self.verbose, client_address).serve()
        except Exception as e:  # noqa: BLE001 - one connection never takes the server down
            self.stats["errors"] += 1
            sys.stderr.write(f"ctjax serve: connection {client_address}: {type(e).__name__}: {e}\n")
        finally:
            _linger_close(request)
            with self.active_lock:
                self.active.discard(request)
            self.slots.release()

    def close_connections(self) -> None:
        with self.active_lock:
            for s in list(self.active):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass


def _linger_close(sock: socket.socket, seconds: float = 1.0, max_bytes: int = 1 << 20) -> None:
    """Close after an answer without losing it: stop sending, read (and drop) what the client still
    sends for a moment, then close (closing with unread data would reset the connection, and the client
    could lose the answer before reading it)."""
    try:
        sock.shutdown(socket.SHUT_WR)
        deadline, got = time.monotonic() + seconds, 0
        while got < max_bytes:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            sock.settimeout(remaining)
            chunk = sock.recv(65536)
            if not chunk:
                break
            got += len(chunk)
    except OSError:
        pass
    finally:
        sock.close()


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
            self.httpd = _HTTPServer((host, port), self.service, limits, verbose)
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
def serve(run_dir, *, host: str = "127.0.0.1", port: int = 8000, max_batch: int = 16, max_wait_ms: float = 2.0,
          max_image_side: int = 4096, strict_size: bool = False, warmup: bool = True, verbose: bool = False,
          limits: Limits | None = None) -> int:
    """Load the model of ``run_dir`` (a run or model directory) and serve it until SIGTERM or Ctrl-C
    (``ctjax serve``); prints the compiled buckets and the URL once listening. Returns 0."""
    limits = Limits() if limits is None else limits
    model = export.load_model(run_dir)
    try:
        is_loopback = ipaddress.ip_address(host).is_loopback
    except ValueError:
        is_loopback = host == "localhost"
    if not is_loopback:
        print(f"ctjax serve: WARNING binding {host}: reachable from other machines, no authentication",
              file=sys.stderr)
    srv = CrossTracerServer(model, host, port, max_batch=max_batch, max_wait_ms=max_wait_ms,
                            max_body_bytes=limits.max_body_bytes, max_image_side=max_image_side,
                            strict_size=strict_size, warmup=warmup, verbose=verbose, limits=limits)
    print(f"ctjax serve: {Path(model.model_dir or run_dir)} ({model.proposer} proposer), buckets "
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
        srv.httpd.close_connections()
        srv.service.close()
    return 0
