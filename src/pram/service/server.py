"""Run the service: read the token, load the maps, bind, hand the socket to uvicorn."""
from __future__ import annotations

import dataclasses
import ipaddress
import logging
import socket
from pathlib import Path
from typing import Sequence

from .. import PramError
from ..config import ServeConfig

logger = logging.getLogger("pram")


def read_token(path: Path | str | None) -> str | None:
    """The bearer token: the file's first line, stripped. None without a file."""
    if path is None:
        return None
    path = Path(path)
    if not path.is_file():
        raise PramError(f"token file not found: {path}")
    lines = path.read_text().strip().splitlines()
    token = lines[0].strip() if lines else ""
    if len(token) < 8 or any(c.isspace() for c in token):
        raise PramError(f"{path}: the token must be one line of at least 8 characters without spaces")
    return token


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def exposure_warning(host: str, port: int, has_token: bool) -> str | None:
    """What to warn about when the service is reachable from beyond this machine (None: loopback)."""
    if is_loopback(host):
        return None
    return (f"pram serve listens on {host}:{port}, reachable from other machines"
            + ("" if has_token else ", and without --token-file anyone who reaches it can use it"))


def bind(host: str, port: int) -> socket.socket:
    """A listening socket (port 0: a free one), or a one-line PramError."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
        sock.listen(2048)
    except OSError as e:
        sock.close()
        raise PramError(f"cannot listen on {host}:{port}: {e.strerror or e}") from None
    sock.set_inheritable(True)
    return sock


def serve(works: Sequence[Path | str], cfg: ServeConfig, token_file: Path | str | None = None,
          sock: socket.socket | None = None, log_level: str = "warning", on_ready=None,
          loader=None) -> None:
    """Load every WORK, then serve until SIGTERM / SIGINT (in-flight requests finish first). loader(work)
    -> Localizer (default Localizer.from_work: the WORK's own configuration), for loads and reloads."""
    import torch
    import uvicorn

    from .app import create_app
    from .maps import MapRegistry
    from .workers import available_cores, default_workers, torch_threads_per_worker

    if cfg.workers < 0 or cfg.queue_size < 0:
        raise PramError("--workers and --queue must be >= 0")
    if cfg.max_upload_mb <= 0 or cfg.max_pixels <= 0:
        raise PramError("--max-upload-mb and --max-pixels must be positive")
    if cfg.torch_threads < 0:
        raise PramError("--torch-threads must be >= 0 (0: cores // workers)")
    token = read_token(token_file)
    workers = cfg.workers or default_workers()
    threads = torch_threads_per_worker(cfg.torch_threads, workers)
    # process-wide, before any worker thread runs torch (each thread takes the count at its first
    # parallel op); the pool's initializer sets it again on each worker thread
    torch.set_num_threads(threads)
    logger.info("pram serve: %d worker(s), %d torch thread(s) each (%d cores)", workers, threads,
                available_cores())
    maps = MapRegistry.load(works, loader)  # before listening: /healthz answers 200 from the first request
    if sock is None:
        sock = bind(cfg.host, cfg.port)
    host, port = sock.getsockname()[:2]
    warning = exposure_warning(str(host), int(port), token is not None)
    if warning:
        logger.warning(warning)
    app = create_app(maps, dataclasses.replace(cfg, workers=workers), token, torch_threads=threads)
    config = uvicorn.Config(app, log_level=log_level, access_log=log_level in ("info", "debug"),
                            lifespan="on", timeout_graceful_shutdown=int(cfg.graceful_timeout_s),
                            # connections beyond this get uvicorn's own 503; localize requests are
                            # bounded much earlier by the worker queue
                            limit_concurrency=64 + 4 * (cfg.queue_size + max(cfg.workers, 2)))
    server = uvicorn.Server(config)
    if on_ready is not None:
        on_ready(f"http://{host}:{port}", maps.names(),
                 f"{workers} worker(s), {threads} torch thread(s) each")
    server.run(sockets=[sock])
