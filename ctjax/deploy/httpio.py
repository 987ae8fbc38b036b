"""The server's HTTP side: a strict HTTP/1.1 reader with its limits, and the connection accounting that
keeps one client from starving the others (standard library only; ``http.server`` parses leniently and
bounds no total request time). The service it serves (``ctjax.deploy.serve.TraceService``) is seen only
through ``Service``: a route table and ``respond``. Every HTTP limit lives here: a field of ``Limits``
(``ctjax serve`` flags, docs/serving.md), checked in ``_Connection`` (request line, headers, body, times)
or ``HTTPServer`` (connections); one field, ``max_decodes``, sizes the service's decode slots.

Time: a request's headers must arrive within ``header_timeout_s`` of its first byte (``_read_head``) and
its body within ``request_timeout_s`` of it (``_read_body``); every read waits only for what is left of
that deadline (``_recv``), so a client dribbling a byte at a time is cut off on time; a kept-alive
connection waits ``idle_timeout_s`` for its next request. Size: the request line (414), the header
fields and bytes (431) and the body (413, refused from Content-Length before it is read).
Connections: ``HTTPServer`` (its docstring and docs/serving.md give the fairness rules).
"""

from __future__ import annotations

import dataclasses
import http
import json
import math
import re
import socket
import socketserver
import sys
import threading
import time
import urllib.parse
from collections.abc import Callable, Mapping
from typing import Protocol

#: upper bounds of the HTTP settings (``ctjax serve`` flags; docs/serving.md)
MAX_CONNECTIONS = 4096
MAX_BODY_MB = 1024

class RequestError(Exception):
    """A client error: HTTP status and message."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status
        self.message = message
        self.allow: tuple[str, ...] = ()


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
    max_connections_per_client: int = 16  # open connections from one peer address; its next one gets 503
    reserved_connections: int = 4  # of max_connections (at most an eighth of them), kept for peers holding none

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 and math.isfinite(v)):
                raise ValueError(f"{f.name}: expected a positive number, got {v!r}")

    @property
    def reserve(self) -> int:
        """Connections kept for new peers: ``reserved_connections``, at most ``max_connections // 8``."""
        return min(self.reserved_connections, self.max_connections // 8)


_TOKEN = re.compile(rb"[!#$%&'*+\-.^_`|~0-9A-Za-z]+")
_BAD_VALUE = re.compile(rb"[\x00-\x08\x0a-\x1f\x7f]")
_BARE_LF = re.compile(rb"(?<!\r)\n")


class Service(Protocol):
    """What the HTTP side needs of the service behind it (``ctjax.deploy.serve.TraceService``)."""

    #: path -> the methods it answers (a request to another path is 404, another method 405)
    routes: Mapping[str, tuple[str, ...]]
    #: how the routes are named to a client in 404/405 answers, e.g. ("GET /healthz", "POST /v1/trace")
    endpoints: tuple[str, ...]

    def respond(self, method: str, path: str, query: str, header: Callable[[str], str | None], body: bytes,
                t0: float, deadline: float) -> dict:
        """The JSON answer (status 200) to a routed request, or RequestError. ``header(name)`` is the one
        value of a header (None if absent; 400 if repeated), ``t0`` a ``time.perf_counter()`` value when
        the request was parsed, ``deadline`` a ``time.monotonic()`` value its answer is due by."""
        ...


def methods_of(routes: Mapping[str, tuple[str, ...]]) -> tuple[str, ...]:
    """Every method some route answers, in the order of first appearance (the ``Allow`` of a 405 to an
    unknown method)."""
    return tuple(dict.fromkeys(m for ms in routes.values() for m in ms))


class _Closed(Exception):
    """The peer went away (or the connection must end without an answer)."""


class _Connection:
    """One client connection: strict HTTP/1.1 parsing with per-request deadlines (standard library)."""

    def __init__(self, sock: socket.socket, service: Service, limits: Limits, verbose: bool, peer):
        self.sock, self.service, self.limits, self.verbose, self.peer = sock, service, limits, verbose, peer
        self.methods = methods_of(service.routes)
        self.buf = bytearray()
        self.waiting = True  # for (the headers of) a request: the server may reclaim this slot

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
        self.waiting = True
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
                self.waiting = False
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
        if method not in self.methods:
            e = RequestError(405, f"method {method[:40]!r}: not allowed; use {' or '.join(self.service.endpoints)}")
            e.allow = self.methods
            raise e
        url = urllib.parse.urlsplit(target)
        allowed = self.service.routes.get(url.path)
        if allowed is None:
            raise RequestError(404, f"no such endpoint {url.path[:200]!r}; endpoints: "
                                    f"{', '.join(self.service.endpoints)}")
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
        answer = self.service.respond(method, url.path, url.query, lambda name: self._one(headers, name), body,
                                      t0, deadline)
        self._send(200, answer, close=close, head_only=method == "HEAD")
        self._log(f"{method} {url.path} -> 200")
        return close

    def _continue(self) -> None:
        self.sock.settimeout(self.limits.write_timeout_s)
        try:
            self.sock.sendall(b"HTTP/1.1 100 Continue\r\n\r\n")
        except OSError:
            raise _Closed from None


class HTTPServer(socketserver.ThreadingTCPServer):
    """Accepts connections and serves each in its own daemon thread with ``_Connection``, fairly:

    * at most ``limits.max_connections`` open; ``reserved_connections`` of them only for a peer address
      that holds none yet, so new clients get in while one client holds many;
    * at most ``max_connections_per_client`` from one peer address;
    * when every slot is taken and a new peer arrives, the connection that has waited longest for its
      request's headers (or kept-alive idle), of the peer holding the most, is closed to make room: a
      stalled request gives its slot back at once, not only on its header deadline.
    Refused connections get 503 with ``Retry-After: 1`` and are closed."""

    daemon_threads = True
    allow_reuse_address = True
    block_on_close = False
    request_queue_size = 128

    def __init__(self, address, service: Service, limits: Limits, verbose: bool):
        self.service, self.limits, self.verbose = service, limits, verbose
        self.active: dict[socket.socket, tuple[str, float, _Connection | None]] = {}
        self.per_peer: dict[str, int] = {}
        self.active_lock = threading.Lock()
        self.stats = {"connections": 0, "refused_busy": 0, "refused_per_client": 0, "reclaimed": 0, "errors": 0}
        super().__init__(address, socketserver.BaseRequestHandler)

    def _refuse(self, request, why: str) -> None:
        body = json.dumps({"error": why, "status": 503}).encode()
        try:
            request.settimeout(0.2)
            request.sendall(b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\n"
                            b"Retry-After: 1\r\nConnection: close\r\nContent-Length: "
                            + str(len(body)).encode() + b"\r\n\r\n" + body)
        except OSError:
            pass
        self.shutdown_request(request)

    def _admit(self, request, peer: str) -> str | None:
        """Register ``request`` (None) or say why it is refused; under ``active_lock``."""
        lim = self.limits
        mine, total = self.per_peer.get(peer, 0), len(self.active)
        if mine >= lim.max_connections_per_client:
            self.stats["refused_per_client"] += 1
            return (f"server busy: {lim.max_connections_per_client} connections open from {peer}; close one or "
                    "retry later")
        if total >= lim.max_connections - lim.reserve and (mine > 0 or total >= lim.max_connections):
            victim = self._reclaimable() if mine == 0 else None
            if victim is None:
                self.stats["refused_busy"] += 1
                return f"server busy: {total} connections open; retry later"
            self.stats["reclaimed"] += 1
            try:
                victim.shutdown(socket.SHUT_RDWR)  # its thread ends and gives the slot back
            except OSError:
                pass
            v_peer, _, v_conn = self.active.pop(victim)
            self.per_peer[v_peer] -= 1
            if v_conn is not None:
                v_conn.waiting = False
        self.active[request] = (peer, time.monotonic(), None)
        self.per_peer[peer] = mine + 1
        return None

    def _reclaimable(self) -> socket.socket | None:
        """The longest-waiting connection (no request in progress) of the peer holding the most, if any."""
        best, key = None, None
        for sock, (peer, since, conn) in self.active.items():
            if conn is None or not conn.waiting:
                continue
            k = (self.per_peer.get(peer, 0), -since)
            if key is None or k > key:
                best, key = sock, k
        return best if key is not None and key[0] > 1 else None

    def process_request(self, request, client_address):
        peer = str(client_address[0]) if client_address else "?"
        with self.active_lock:
            why = self._admit(request, peer)
        if why is not None:
            self._refuse(request, why)
            return
        self.stats["connections"] += 1
        try:
            super().process_request(request, client_address)
        except Exception:
            self._forget(request)
            raise

    def _forget(self, request) -> None:
        with self.active_lock:
            entry = self.active.pop(request, None)
            if entry is not None:
                self.per_peer[entry[0]] -= 1
                if not self.per_peer[entry[0]]:
                    del self.per_peer[entry[0]]

    def process_request_thread(self, request, client_address):
        try:
            request.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # no Nagle/delayed-ACK stall
            conn = _Connection(request, self.service, self.limits, self.verbose, client_address)
            with self.active_lock:
                if request in self.active:
                    peer, since, _ = self.active[request]
                    self.active[request] = (peer, since, conn)
            conn.serve()
        except Exception as e:  # noqa: BLE001 - one connection never takes the server down
            self.stats["errors"] += 1
            sys.stderr.write(f"ctjax serve: connection {client_address}: {type(e).__name__}: {e}\n")
        finally:
            self._forget(request)  # before lingering: a connection that has answered holds no slot
            _linger_close(request)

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
