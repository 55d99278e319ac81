"""``sfmap serve``: the localizer as an HTTP service (needs the serve extra)."""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import socket
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated

import typer

from .common import EXIT_FAILURE, EXIT_USAGE, echo, fail
from .options import FEATURE_SCALE, RATIO, SIFT_CONTRAST, WEAK_TEXTURE


def serve_command(
    map_path: Annotated[str, typer.Argument(metavar="MAP", help="Map with depth and a "
                                                              "descriptor set, or an ENU "
                                                              "tile set of such maps.")],
    host: Annotated[str, typer.Option(help="Address to listen on (another than 127.0.0.1 "
                                           "exposes the service to the network).")]
    = "127.0.0.1",
    port: Annotated[int, typer.Option(help="TCP port.", min=1, max=65535)] = 8750,
    workers: Annotated[int, typer.Option(help="Localizer processes (sessions are spread "
                                              "over them; one per core).", min=1)] = 1,
    token: Annotated[str | None, typer.Option(help="Bearer token clients must send "
                                                   "(default $SFMAP_TOKEN; none: open).")]
    = None,
    max_body_mb: Annotated[float, typer.Option(help="Largest request body, MB.", min=0.01)]
    = 20.0,
    max_pixels: Annotated[int, typer.Option(help="Largest query image, pixels.", min=64)]
    = 50_000_000,
    max_queue: Annotated[int, typer.Option(help="Localize requests waiting or running at "
                                                "once; more get 503 with Retry-After.",
                                           min=1)] = 32,
    idle: Annotated[float, typer.Option(help="Seconds after which an idle session ends.",
                                        min=1)] = 300.0,
    retrieval: Annotated[str, typer.Option(help="sas (needs odometry), single or naive.")]
    = "sas",
    fgo: Annotated[int, typer.Option(help="Factor-graph window (frames; 1 disables).", min=1)]
    = 10,
    features: Annotated[str, typer.Option(help="Local features: sift or a registered model "
                                               "(e.g. xfeat).")] = "sift",
    descriptor_set: Annotated[str | None, typer.Option(help="Descriptor set to retrieve "
                                                            "with.")] = None,
    feature_scale: FEATURE_SCALE = 0.75,
    sift_contrast: SIFT_CONTRAST = 0.04,
    ratio: RATIO = 0.8,
    weak_texture: WEAK_TEXTURE = 512,
    cors: Annotated[list[str] | None, typer.Option(help="An origin allowed to call from a "
                                                        "browser (repeat; default: none).")]
    = None,
    cache: Annotated[Path | None, typer.Option(help="Remote tile sets: folder of downloaded "
                                                    "tiles.")] = None,
) -> None:
    """Serve the localizer over HTTP: device sessions (POST /sessions, then POST
    /sessions/ID/localize with the image as the body), one-shot POST /localize, GET /map,
    /health, /metrics (Prometheus) and the OpenAPI docs at /docs. Answers carry the fields
    of a row of sfmap localize and an OGC GeoPose (Basic-Quaternion); ?format=geopose (or
    Accept: application/geopose+json) answers with the GeoPose alone.

    Each worker opens the map once; a session stays on one worker, its requests run in
    order; a worker that dies is restarted and its sessions answer 404 (open new ones).
    Ctrl-C or SIGTERM stops accepting, finishes the requests in flight, then exits 0; an
    address in use or a map the workers cannot open is one error line, exit 1.

    Example: sfmap serve city.sfmap.h5 --workers 2 --token s3cret, then curl -X POST
    -H 'Authorization: Bearer s3cret' --data-binary @frame.jpg -H 'Content-Type:
    image/jpeg' 'http://127.0.0.1:8750/localize?format=geopose'
    """
    try:
        import uvicorn

        from sfmap_tools.serve import ServeSettings, create_app
        from sfmap_tools.serve.pool import WorkerPool
        _GracefulServer = _uvicorn_server()
    except ImportError as exc:
        raise fail(f"sfmap serve needs the serve extra: pip install 'sfmap[serve]' ({exc})",
                   EXIT_USAGE) from None
    from sfmap_format.tiles import is_tileset_path
    from sfmap_tools.localize import LocalizerConfig, check_config

    if not map_path.lower().startswith(("http://", "https://")) and not Path(map_path).exists():
        raise fail(f"{map_path}: no such map or tile set", EXIT_USAGE)
    if retrieval not in ("sas", "single", "naive"):
        raise fail("--retrieval must be sas, single or naive", EXIT_USAGE)
    config = LocalizerConfig(retrieval=retrieval, fgo_window=fgo, features=features,
                             descriptor_set=descriptor_set, max_pixels=max_pixels,
                             feature_scale=feature_scale, sift_contrast=sift_contrast,
                             ratio=ratio, weak_texture_features=weak_texture)
    check_config(config)
    tiled = {"cache_dir": cache} if is_tileset_path(map_path) and cache is not None else {}
    settings = ServeSettings(map_path=map_path, config=config, workers=workers,
                             token=token or os.environ.get("SFMAP_TOKEN") or None,
                             max_body_bytes=int(max_body_mb * 1024 * 1024),
                             max_queue=max_queue, session_idle_s=idle,
                             cors_origins=tuple(cors or ()), tiled=tiled)
    if host not in ("127.0.0.1", "localhost", "::1"):
        echo(f"warning: listening on {host}: reachable from the network"
             + ("" if settings.token else " with no token (--token)"), err=True)
    listening = _bind(host, port)  # a port in use is one error line, before any worker
    pool = WorkerPool(map_path, config, workers, tiled)
    server = _GracefulServer(uvicorn.Config(create_app(settings, pool), host=host, port=port,
                                            log_level="warning", timeout_graceful_shutdown=30))

    async def serve() -> None:
        await pool.start()  # a map the workers cannot open: one error line, exit 1
        await server.serve(sockets=[listening])

    asyncio.run(serve())
    if not server.started:
        raise fail(f"could not serve on {host}:{port} (in use, or the map did not open: see "
                   "above)", EXIT_FAILURE)


def _bind(host: str, port: int) -> socket.socket:
    """The listening socket (uvicorn serves on it), or a failure naming the address."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    listening = socket.socket(family, socket.SOCK_STREAM)
    listening.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        listening.bind((host, port))
    except OSError as exc:
        listening.close()
        raise fail(f"{host}:{port}: cannot listen there ({exc.strerror or exc})",
                   EXIT_FAILURE) from None
    return listening


def _uvicorn_server() -> type:
    import uvicorn

    class GracefulServer(uvicorn.Server):  # type: ignore[misc]
        """uvicorn's server, ending with exit status 0 after a stop asked by SIGTERM or
        Ctrl-C (uvicorn raises the signal again once it has shut down)."""

        @contextlib.contextmanager
        def capture_signals(self) -> Iterator[None]:
            handled = (signal.SIGINT, signal.SIGTERM)
            previous = {sig: signal.signal(sig, self.handle_exit) for sig in handled}
            try:
                yield
            finally:
                for sig, handler in previous.items():
                    signal.signal(sig, handler)

    return GracefulServer


def register(app: typer.Typer) -> None:
    app.command("serve")(serve_command)
