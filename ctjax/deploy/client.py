"""Robot-side client for ``ctjax serve`` (standard library + OpenCV for PNG/JPEG encoding).

    from ctjax.deploy.client import CrossTracerClient
    client = CrossTracerClient("http://127.0.0.1:8000")
    out = client.trace(frame_uint8_HxWx3_rgb, instruction="go to the red door", embodiments=("wheeled",))
    out["traces"]["wheeled"]["trace_px"]   # float32 [N, 2] pixels of the sent frame, [x, y] = [col, row]

One client keeps one HTTP/1.1 connection alive (reconnecting once if the server closed it; the server
closes it after every error answer and after ``--idle-timeout-s`` of silence); use one client per
thread. An answer the server sends before the whole body went out (413 for a body over its limit) is
read and raised as ``CrossTracerError``, not lost in a broken pipe.
"""

from __future__ import annotations

import base64
import http.client
import json
import urllib.parse
from collections.abc import Sequence

import cv2
import numpy as np


class CrossTracerError(RuntimeError):
    """The server answered with an error status (``status``, ``message``)."""

    def __init__(self, status: int, message: str):
        super().__init__(f"HTTP {status}: {message}")
        self.status = status
        self.message = message


def encode_image(image_uint8: np.ndarray, fmt: str = "png", jpeg_quality: int = 90) -> bytes:
    """uint8 RGB [H, W, 3] (or grey [H, W]) -> PNG or JPEG bytes."""
    im = np.asarray(image_uint8)
    if im.dtype != np.uint8 or im.ndim not in (2, 3) or (im.ndim == 3 and im.shape[-1] != 3):
        raise ValueError(f"image: expected uint8 RGB [H, W, 3], got {im.dtype} {tuple(im.shape)}")
    bgr = im if im.ndim == 2 else np.ascontiguousarray(im[..., ::-1])
    if fmt == "png":
        ok, buf = cv2.imencode(".png", bgr)
    elif fmt in ("jpeg", "jpg"):
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    else:
        raise ValueError(f"fmt: expected 'png' or 'jpeg', got {fmt!r}")
    if not ok:
        raise ValueError("image: encoding failed")
    return buf.tobytes()


def _arrays(resp: dict) -> dict:
    """Lists of points in a response -> float32 numpy arrays."""
    for key in ("t_init", "t_init_px"):
        if key in resp:
            resp[key] = np.asarray(resp[key], np.float32)
    for tr in resp.get("traces", {}).values():
        for key in ("trace", "trace_px"):
            tr[key] = np.asarray(tr[key], np.float32)
    return resp


class CrossTracerClient:
    def __init__(self, url: str = "http://127.0.0.1:8000", *, timeout: float = 30.0, fmt: str = "png",
                 raw: bool = False):
        u = urllib.parse.urlsplit(url)
        if u.scheme not in ("http", "") or not u.hostname:
            raise ValueError(f"url: expected http://host:port, got {url!r}")
        self.host, self.port = u.hostname, u.port or 80
        self.timeout = timeout
        self.fmt = fmt
        self.raw = raw
        self._conn: http.client.HTTPConnection | None = None

    def _request(self, method: str, path: str, body: bytes | None = None, headers: dict | None = None) -> dict:
        for attempt in (0, 1):
            if self._conn is None:
                self._conn = http.client.HTTPConnection(self.host, self.port, timeout=self.timeout)
            try:
                try:
                    self._conn.request(method, path, body=body, headers=headers or {})
                except (BrokenPipeError, ConnectionResetError):
                    # the server may have answered early (413 from Content-Length) and closed while the
                    # body was still being sent: read that answer if there is one
                    resp = self._early_answer()
                    if resp is None:
                        raise
                else:
                    resp = self._conn.getresponse()
                data = resp.read()
                if resp.getheader("Connection", "").lower() == "close":
                    self.close()
                break
            except (http.client.RemoteDisconnected, BrokenPipeError, ConnectionResetError,
                    http.client.CannotSendRequest, http.client.ResponseNotReady):
                self.close()
                if attempt:
                    raise
        try:
            obj = json.loads(data)
        except json.JSONDecodeError:
            raise CrossTracerError(resp.status, f"non-JSON answer: {data[:200]!r}") from None
        if resp.status >= 400:
            raise CrossTracerError(resp.status, obj.get("error", str(obj)) if isinstance(obj, dict) else str(obj))
        return obj

    def _early_answer(self):
        try:
            return self._conn.getresponse()
        except (OSError, http.client.HTTPException):
            return None

    def health(self) -> dict:
        return self._request("GET", "/healthz")

    def trace(self, image_uint8, instruction: str | None = None, goal_px=None,
              embodiments: Sequence[str | int] = ("wheeled",), *, raw: bool | None = None) -> dict:
        """Traces for one frame (uint8 RGB [H, W, 3] of any size, or already encoded PNG/JPEG bytes).

        ``goal_px``: [x, y] pixels of this frame (x = column, y = row) or None. Returns the server's
        JSON with traces as float32 arrays (see ``ctjax.deploy.serve``). Raises CrossTracerError on 4xx/5xx."""
        if isinstance(image_uint8, (bytes, bytearray)):
            data, fmt = bytes(image_uint8), ("png" if image_uint8[:4] == b"\x89PNG" else "jpeg")
        else:
            data, fmt = encode_image(image_uint8, self.fmt), self.fmt
        embs = [embodiments] if isinstance(embodiments, (str, int)) else list(embodiments)
        goal = None if goal_px is None else [float(v) for v in goal_px]
        if self.raw if raw is None else raw:
            q = {"embodiments": ",".join(str(e) for e in embs)}
            if instruction is not None:
                q["instruction"] = instruction
            if goal is not None:
                q["goal_px"] = f"{goal[0]!r},{goal[1]!r}"
            path = "/v1/trace?" + urllib.parse.urlencode(q)
            headers = {"Content-Type": "image/png" if fmt == "png" else "image/jpeg"}
            return _arrays(self._request("POST", path, data, headers))
        body = json.dumps({"image": base64.b64encode(data).decode("ascii"), "instruction": instruction,
                           "goal_px": goal, "embodiments": embs}).encode()
        return _arrays(self._request("POST", "/v1/trace", body, {"Content-Type": "application/json"}))

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
