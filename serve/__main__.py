"""``python -m serve --model DIR [--host 127.0.0.1] [--port 8000] [--backend ort|ts|openvino|openvino-int8]``

Every option falls back to its ``ADMAP_*`` environment variable, then to the default
(:mod:`serve.settings`). The bearer token is read from ``ADMAP_API_TOKEN`` only, never from
the command line (it would show in ``ps``). Exit status 2: bad settings or a model directory
that fails its checks (one line on stderr); 1: the server could not bind.
"""
from __future__ import annotations

import argparse
import sys

from .settings import BACKENDS


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m serve", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", dest="model_dir", help="exported model directory (ADMAP_MODEL_DIR)")
    ap.add_argument("--host", help="bind address (ADMAP_HOST, default 127.0.0.1; 0.0.0.0 to expose)")
    ap.add_argument("--port", type=int, help="port (ADMAP_PORT, default 8000)")
    ap.add_argument("--backend", choices=list(BACKENDS),
                    help="ONNX Runtime, TorchScript or OpenVINO (ADMAP_BACKEND, default ort)")
    ap.add_argument("--threads", type=int, help="inference threads (ADMAP_THREADS, default: all cores)")
    ap.add_argument("--workers", type=int, help="decode/preprocess threads (ADMAP_WORKERS, default 2)")
    ap.add_argument("--max-queue", type=int, help="frames admitted at once, 503 beyond (ADMAP_MAX_QUEUE, default 8)")
    ap.add_argument("--max-body-bytes", type=int, help="request body limit (ADMAP_MAX_BODY_BYTES, default 64 MiB)")
    ap.add_argument("--body-timeout-s", type=float,
                    help="whole request body within this many seconds, 408 beyond (ADMAP_BODY_TIMEOUT_S, default 60)")
    ap.add_argument("--header-timeout-s", type=float, help="request line and headers within this many seconds, "
                    "408 and close beyond (ADMAP_HEADER_TIMEOUT_S, default 10)")
    ap.add_argument("--keep-alive-s", type=float,
                    help="idle keep-alive connections closed after (ADMAP_KEEP_ALIVE_S, default 5)")
    ap.add_argument("--max-requests", type=int, help="open requests at once (uploading or queued), 503 beyond; "
                    "/healthz and /readyz exempt (ADMAP_MAX_REQUESTS, default 64)")
    ap.add_argument("--max-connections", type=int,
                    help="open connections, 503 and close beyond (ADMAP_MAX_CONNECTIONS, default 512)")
    ap.add_argument("--max-points", type=int, help="lidar point limit (ADMAP_MAX_POINTS, default 2000000)")
    ap.add_argument("--score-threshold", type=float,
                    help="default score threshold (ADMAP_SCORE_THRESHOLD, default 0.3)")
    ap.add_argument("--log-level", help="critical|error|warning|info|debug (ADMAP_LOG_LEVEL, default info)")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    from .settings import SettingsError, from_env

    try:
        settings = from_env(**vars(args))
    except SettingsError as exc:
        print(f"admap serve: error: {exc}", file=sys.stderr, flush=True)
        return 2
    from .app import create_app

    try:
        app = create_app(settings)
    except SystemExit as exc:
        return int(exc.code or 2)
    import uvicorn

    from .protocol import guarded_protocol

    # no limit_concurrency: its refusal is plain text and counts half-open connections; the
    # limits are the protocol's (connections, headers) and the app's (requests, body, queue)
    config = uvicorn.Config(app, host=settings.host, port=settings.port, log_level=settings.log_level,
                            http=guarded_protocol(settings), server_header=False, proxy_headers=False,
                            timeout_keep_alive=settings.keep_alive_s, timeout_graceful_shutdown=30)
    server = uvicorn.Server(config)
    server.run()
    return 0 if server.started else 1


if __name__ == "__main__":
    sys.exit(main())
