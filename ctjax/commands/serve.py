"""`ctjax serve`: the HTTP inference server (``ctjax.deploy.serve``: endpoints there; HTTP limits in
``ctjax.deploy.httpio.Limits``)."""

from __future__ import annotations

import argparse
import sys

from ctjax.deploy import httpio
from ctjax.deploy import serve as SV
from ctjax.errors import int_in, positive_float


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", help="a run directory (with model/) or a model directory")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default: localhost only)")
    p.add_argument("--port", type=int_in(0, 65535), default=8000, help="port (0 = any free port, printed at start)")
    p.add_argument("--max-batch", type=int_in(1, SV.MAX_BATCH), default=16, help="most rows (image x embodiment) in one device call")
    p.add_argument("--max-wait-ms", type=positive_float, default=2.0, help="how long a batch waits for more requests")
    p.add_argument("--max-body-mb", type=positive_float, default=16.0, help="largest request body accepted")
    p.add_argument("--max-image-side", type=int_in(1, SV.MAX_IMAGE_SIDE), default=4096, help="largest image width/height accepted")
    p.add_argument("--strict-size", action="store_true", help="accept only images of exactly the model size")
    p.add_argument("--max-connections", type=int_in(1, httpio.MAX_CONNECTIONS), default=httpio.Limits.max_connections,
                   help="open connections at most (the next gets 503)")
    p.add_argument("--max-decodes", type=int_in(1, 256), default=httpio.Limits.max_decodes,
                   help="requests parsed and decoded at once (bounds memory, see docs/benchmarks_serve.md)")
    p.add_argument("--max-connections-per-client", type=int_in(1, httpio.MAX_CONNECTIONS),
                   default=httpio.Limits.max_connections_per_client,
                   help="open connections from one client address at most (its next gets 503)")
    p.add_argument("--header-timeout-s", type=positive_float, default=httpio.Limits.header_timeout_s,
                   help="seconds from a request's first byte to the end of its headers (408 beyond)")
    p.add_argument("--request-timeout-s", type=positive_float, default=httpio.Limits.request_timeout_s,
                   help="seconds from a request's first byte to the end of its body (408 beyond)")
    p.add_argument("--idle-timeout-s", type=positive_float, default=httpio.Limits.idle_timeout_s,
                   help="seconds a kept-alive connection may wait for its next request")
    p.add_argument("--no-warmup", action="store_true", help="do not compile the batch buckets at start")
    p.add_argument("--verbose", action="store_true", help="log every request to stderr")


def run(args) -> int:
    if args.max_body_mb > httpio.MAX_BODY_MB:
        raise ValueError(f"--max-body-mb: expected a number in (0, {httpio.MAX_BODY_MB}], got {args.max_body_mb}")
    limits = httpio.Limits(max_body_bytes=int(args.max_body_mb * (1 << 20)), max_connections=args.max_connections,
                       max_connections_per_client=args.max_connections_per_client,
                       max_decodes=args.max_decodes, header_timeout_s=args.header_timeout_s,
                       request_timeout_s=args.request_timeout_s, idle_timeout_s=args.idle_timeout_s)
    warning = SV.exposure_warning(args.host)
    if warning:
        print(f"ctjax serve: {warning}", file=sys.stderr)
    srv = SV.make_server(args.run, host=args.host, port=args.port, max_batch=args.max_batch,
                         max_wait_ms=args.max_wait_ms, max_image_side=args.max_image_side,
                         strict_size=args.strict_size, warmup=not args.no_warmup, verbose=args.verbose, limits=limits)
    for line in SV.startup_lines(srv, args.run):
        print(f"ctjax serve: {line}", flush=True)
    SV.serve_until_stopped(srv)
    return 0
