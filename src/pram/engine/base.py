"""Where stages run, without the stages knowing: the `Engine` interface and the local engine.

A stage that runs over many items (feature extraction over images, pair matching over pairs, batch
localization over queries) is a `Stage`: a picklable object that a worker sets up once (`setup`: load a
model) and then runs on one item after another (`run`: a pure function of the item and the stage's
settings). An `Engine` runs a stage over items and streams `(index, result)` back as results finish; the
caller writes them as they come (features.h5, matches.h5, a pose file), so a killed run resumes as it
always did. `LocalEngine` runs the stage in this process, in order: what pram did before engines (the
default). `pram.engine.ray_engine.RayEngine` runs it on a Ray cluster; that module is the only one that
imports ray, and only `pram.engine.choose.engine_for(EngineOptions(name="ray"))` imports it.

`Engine.share(obj)` gives a handle that stands for obj in an item or as an attribute of a stage (a
worker sees obj): the local engine's handle is obj itself, the Ray engine's an object-store reference,
so that data many items need (an image's features, the map file) travels once.
"""
from __future__ import annotations

import logging
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Iterator

from .. import PramError

logger = logging.getLogger("pram")

ENGINES = ("local", "ray")


@dataclass(frozen=True)
class EngineOptions:
    """Which engine runs a command's stages (`--engine`, `--ray-address`, `--workers`, `--ship-images`)."""
    name: str = "local"  # local | ray
    # ray: a running cluster's address (host:port of `ray start --head`, "auto", ray://...); None: $RAY_ADDRESS,
    # else a local Ray started for the command and stopped after it
    address: str | None = None
    workers: int | None = None  # ray: parallel workers (None: one per CPU of the cluster); training: DDP workers
    ship_images: bool = False  # ray: the driver sends the images' bytes (else workers read the files' paths)
    max_retries: int = 3  # ray: times a task is run again when its worker or node dies

    def check(self) -> "EngineOptions":
        """These options, or a one-line PramError for impossible ones."""
        if self.name not in ENGINES:
            raise PramError(f"unknown engine {self.name!r}; choose from {', '.join(ENGINES)}")
        if self.workers is not None and (not isinstance(self.workers, int) or self.workers < 1):
            raise PramError(f"--workers must be a whole number >= 1, got {self.workers!r}")
        if self.max_retries < 0:
            raise PramError(f"max_retries must be >= 0, got {self.max_retries}")
        if self.name == "local":
            given = [flag for flag, v in (("--ray-address", self.address), ("--workers", self.workers),
                                          ("--ship-images", self.ship_images)) if v]
            if given:
                raise PramError(f"{', '.join(given)} {'is' if len(given) == 1 else 'are'} for --engine ray")
        return self


class Stage(ABC):
    """One step a worker runs on many items: `setup` once per worker, then `run` on each item. A stage is
    sent to workers by pickling, so it holds settings (and shared handles), never a loaded model; `setup`
    loads that into the worker's copy."""

    num_cpus: float = 1.0  # CPUs a worker of this stage takes
    batch_size: int = 1  # items a worker is given at a time (the Ray engine)

    def setup(self) -> None:
        """Load what `run` needs (a model): once per worker, before its first item."""

    @abstractmethod
    def run(self, item: Any) -> Any:
        """The result of one item."""


class Engine(ABC):
    """Runs stages over items; a context manager (`close` on exit)."""

    name: str = ""

    def __init__(self, options: EngineOptions):
        self.options = options

    @property
    def ship_images(self) -> bool:
        """Whether images go to the workers as bytes (else the workers read them by path)."""
        return self.options.ship_images

    @property
    def is_local(self) -> bool:
        return self.name == "local"

    def share(self, obj: Any) -> Any:
        """A handle for obj that an item or a stage attribute may hold; the worker sees obj."""
        return obj

    @abstractmethod
    def map(self, stage: Stage, items: Iterable[Any], total: int | None = None) -> Iterator[tuple[int, Any]]:
        """(index of the item, stage.run(item)) for every item, as results finish. `items` is read lazily
        (a generator may share data just before its item needs it); `total`, their number where known,
        lets an engine cut them into batches that keep all its workers busy. A PramError of the stage is
        raised here as a PramError with its message."""

    def train(self, loop: Callable[[Any], Any], config: Any, workers: int) -> Any:
        """loop(config) on `workers` processes joined in one torch.distributed process group (DDP): what the
        loop of rank 0 returned."""
        raise PramError(f"distributed training needs --engine ray (the {self.name} engine trains in this process)")

    def describe(self) -> dict[str, Any]:
        """What ran the stages, for the summaries (map_summary.json, training_summary.json, ...)."""
        return {"engine": self.name}

    def close(self) -> None:
        """Release the engine (the Ray engine disconnects, and stops a Ray it started)."""

    def __enter__(self) -> "Engine":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class LocalEngine(Engine):
    """The stage in this process, item after item, in order (what pram always did)."""

    name = "local"

    def __init__(self, options: EngineOptions | None = None):
        super().__init__(options or EngineOptions())

    def map(self, stage: Stage, items: Iterable[Any], total: int | None = None) -> Iterator[tuple[int, Any]]:
        ready = False
        for i, item in enumerate(items):
            if not ready:
                stage.setup()
                ready = True
            yield i, stage.run(item)


def local_engine(engine: Engine | None) -> Engine:
    """engine, or the local engine when None (the stages' default)."""
    return engine if engine is not None else LocalEngine()
