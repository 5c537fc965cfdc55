"""The engine of a command's options: the local engine, or the Ray engine imported only when asked for."""
from __future__ import annotations

from .. import PramError
from .base import Engine, EngineOptions, LocalEngine


def engine_for(options: EngineOptions | None = None) -> Engine:
    """The engine of these options (default: local). `--engine ray` without Ray installed, an unreachable
    address or a bad --workers is a one-line PramError."""
    options = (options or EngineOptions()).check()
    if options.name == "local":
        return LocalEngine(options)
    try:
        from .ray_engine import RayEngine
    except ImportError as e:
        if (e.name or "").split(".")[0] != "ray":
            raise
        raise PramError('--engine ray needs Ray on this machine: pip install "pram[ray]"') from None
    return RayEngine(options)
