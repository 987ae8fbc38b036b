"""The micro-batcher: one thread that runs the jitted inference on batches collected from many request
threads.

Handler threads decode and tokenize, then put their rows (one per embodiment) on a queue; the batching
thread takes the first request, then whatever else is queued or still being decoded, waiting at most
``max_wait_ms`` (a lone request does not wait) and up to ``max_batch`` rows, runs the proposer once per
image and the CE-Adapter once per (image, embodiment) row, each padded to the next bucket size (powers
of two up to ``max_batch``) so ``jit`` never recompiles after warm-up, and hands each request its rows
back. Rows are independent (GroupNorm/LayerNorm are per sample), so batching and padding never change a
result.
"""

from __future__ import annotations

import concurrent.futures
import queue
import threading
import time

import numpy as np

from ctjax.deploy import inference
from ctjax.deploy.httpio import RequestError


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
