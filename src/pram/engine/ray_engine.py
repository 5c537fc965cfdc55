"""The Ray engine (`pip install "pram[ray]"`): stages as Ray tasks over a cluster, training on Ray Train.

The only module of pram that imports ray (`engine_for` imports it for `--engine ray` only).

- Connection: `--ray-address ADDR` (host:port of `ray start --head`, "auto", ray://...), else $RAY_ADDRESS,
  else a local Ray started for the command (as many CPUs as this machine has, at least --workers) and stopped
  by `close`. A host:port that does not answer within a few seconds is a one-line PramError.
- `map`: the items in batches of `stage.batch_size` (smaller where the items are too few to give every
  worker two batches), each batch one task (`max_retries`: a task whose worker or node dies runs again
  elsewhere; an error the stage raises is not retried). A worker process sets a stage up once and keeps
  it for the next batches of that stage object, in this map call and the next (one loaded model per
  worker process, as one per actor, but a dead node's work goes to the other nodes' free workers instead
  of waiting for an actor to be placed again). At most two batches per worker are in flight; results are
  yielded as they finish, and the next batch is submitted first, so that workers keep working while the
  driver writes.
- `share`: `ray.put`; handles in items (at their top level or one level into a tuple, list or dict) and
  in a stage's attributes are fetched on the worker.
- `train`: `ray.train.torch.TorchTrainer` with `ScalingConfig(num_workers=N)` (GPUs where the cluster has
  them), the loop run on every worker in one torch.distributed process group; rank 0's return value
  comes back through a small actor (no shared storage is needed).
- Signals: ray.init replaces the process's SIGTERM handler by Ray's own (a stack dump, exit 15); the
  Python handlers from before are put back, and what such a handler raises while Ray waits in native
  code is raised as itself, so that a stopped `pram map` cleans up, exits 143 and resumes.
"""
from __future__ import annotations

import contextlib
import logging
import os
import shutil
import signal
import socket
import tempfile
import threading
import time
import uuid
import weakref
from collections import Counter
from typing import Any, Callable, Iterable, Iterator

import ray
from ray.exceptions import GetTimeoutError, RayError, RayTaskError

from .. import PramError
from .base import Engine, EngineOptions, Stage

logger = logging.getLogger("pram")

CONNECT_TIMEOUT_S = 5.0
IN_FLIGHT_PER_WORKER = 2

# the stage set up in this worker process: {token of the stage, the set-up stage}
_SET_UP: dict[str, Stage] = {}


def _fetch(x: Any) -> Any:
    """x with the object-store handles at its top level (or one level into a tuple, list, dict) fetched."""
    if isinstance(x, ray.ObjectRef):
        return ray.get(x)
    if isinstance(x, tuple):
        return tuple(ray.get(v) if isinstance(v, ray.ObjectRef) else v for v in x)
    if isinstance(x, list):
        return [ray.get(v) if isinstance(v, ray.ObjectRef) else v for v in x]
    if isinstance(x, dict):
        return {k: ray.get(v) if isinstance(v, ray.ObjectRef) else v for k, v in x.items()}
    return x


def _fetch_attributes(obj: Any) -> Any:
    """obj with the object-store handles among its attributes fetched (a plain value: as `_fetch`)."""
    if not hasattr(obj, "__dict__"):
        return _fetch(obj)
    for k, v in list(vars(obj).items()):
        if isinstance(v, ray.ObjectRef):
            setattr(obj, k, ray.get(v))
    return obj


def _stage_here(token: str, stage: Stage) -> Stage:
    """The stage of this token, set up once per worker process (the one before it is dropped)."""
    ready = _SET_UP.get(token)
    if ready is None:
        _SET_UP.clear()
        _fetch_attributes(stage)
        stage.setup()
        _SET_UP[token] = ready = stage
    return ready


@ray.remote
def _run_batch(token: str, stage: Stage, items: list) -> tuple[list, str]:
    s = _stage_here(token, stage)
    return [s.run(_fetch(item)) for item in items], ray.get_runtime_context().get_node_id()


@ray.remote(num_cpus=0)
class _Inbox:
    """Holds what rank 0 of a training returns, for the driver."""

    def __init__(self):
        self.value: Any = None

    def put(self, value: Any) -> None:
        self.value = value

    def get(self) -> Any:
        return self.value


def _check_reachable(address: str) -> None:
    """A host:port address must answer a TCP connection (ray.init would wait much longer)."""
    if address in ("auto", "local") or "://" in address:
        return
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise PramError(f"--ray-address {address!r} is not host:port, 'auto' or ray://host:port")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT_S):
            pass
    except OSError as e:
        raise PramError(f"no Ray cluster answers at {address} ({e.strerror or e}); start one with "
                        "`ray start --head`, or leave --ray-address out for a local Ray") from None


@contextlib.contextmanager
def _python_signal_handlers():
    """ray.init installs Ray's native SIGTERM handler (a stack dump and exit 15) over this process's Python
    one; put the Python handlers of SIGTERM and SIGINT back afterwards (the CLI's: temporary files cleaned
    up, exit 143)."""
    main = threading.current_thread() is threading.main_thread()
    saved = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)} if main else {}
    try:
        yield
    finally:
        for sig, handler in saved.items():
            if handler is not None:
                signal.signal(sig, handler)


@contextlib.contextmanager
def _signals_as_raised():
    """A Python signal handler that raises (the CLI's SIGTERM -> Terminated, Ctrl-C) while Ray waits in
    native code surfaces as "SystemError: ... returned a result with an exception set"; raise what the
    handler raised instead."""
    try:
        yield
    except SystemError as e:
        cause = e.__cause__ or e.__context__
        if isinstance(cause, BaseException) and not isinstance(cause, Exception):
            raise cause from None
        raise


def _as_pram_error(e: RayError, what: str) -> Exception:
    """A stage's PramError as itself (one line); a worker or node that kept dying as a PramError too."""
    cause = getattr(e, "cause", None)
    if isinstance(e, RayTaskError) and isinstance(cause, PramError):
        return PramError(str(cause))
    if isinstance(e, RayTaskError) and cause is not None:
        return cause
    return PramError(f"{what} failed on Ray after {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")


class RayEngine(Engine):
    name = "ray"

    def __init__(self, options: EngineOptions):
        super().__init__(options)
        self.batches_per_node: Counter[str] = Counter()
        # a token per stage object: a stage mapped again (the matcher of every scene) stays set up on the workers
        self._tokens: weakref.WeakKeyDictionary[Stage, str] = weakref.WeakKeyDictionary()
        self._started_here = False
        self._connected_here = False
        self.address = self._connect(options)

    # connection ---------------------------------------------------------------------------------
    def _connect(self, options: EngineOptions) -> str:
        if ray.is_initialized():  # a caller of the Python API connected already: use its Ray, leave it open
            return str(ray.get_runtime_context().gcs_address)
        address = options.address or os.environ.get("RAY_ADDRESS") or None
        common = dict(logging_level=logging.WARNING, log_to_driver=logger.isEnabledFor(logging.INFO))
        try:
            with _python_signal_handlers():
                self._init(address, options, common)
        except PramError:
            raise
        except (ConnectionError, RuntimeError, ValueError) as e:
            where = "start a local Ray" if address is None else f"join the Ray cluster at {address}"
            raise PramError(f"cannot {where}: {str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
        self._connected_here = True
        gcs = str(ray.get_runtime_context().gcs_address)
        logger.info("ray: %s %s, %d nodes, %g CPUs", "started" if self._started_here else "joined", gcs,
                    len(self.alive_nodes()), self.cluster_cpus())
        return gcs

    def _init(self, address: str | None, options: EngineOptions, common: dict) -> None:
        if address is None:
            cpus = max(os.cpu_count() or 1, options.workers or 0)
            ray.init(num_cpus=cpus, include_dashboard=False, **common)
            self._started_here = True
        else:
            _check_reachable(address)
            ray.init(address=address, **common)

    def close(self) -> None:
        if self._connected_here and ray.is_initialized():
            ray.shutdown()
        self._connected_here = False

    # the cluster --------------------------------------------------------------------------------
    @staticmethod
    def alive_nodes() -> list[dict]:
        return [n for n in ray.nodes() if n.get("Alive")]

    @staticmethod
    def cluster_cpus() -> float:
        return float(ray.cluster_resources().get("CPU", 0.0))

    @staticmethod
    def cluster_gpus() -> float:
        return float(ray.cluster_resources().get("GPU", 0.0))

    def parallelism(self, num_cpus: float) -> int:
        """Workers a stage runs on at once: --workers, else as many as the cluster's CPUs hold."""
        if self.options.workers:
            return self.options.workers
        return max(1, int(self.cluster_cpus() // max(num_cpus, 1e-3)))

    def describe(self) -> dict[str, Any]:
        return {"engine": self.name, "address": "local Ray" if self._started_here else self.address,
                "nodes": len(self.alive_nodes()), "cpus": self.cluster_cpus(), "gpus": self.cluster_gpus(),
                "workers": self.options.workers or self.parallelism(1.0), "ship_images": self.ship_images,
                "batches_per_node": {k[:12]: v for k, v in sorted(self.batches_per_node.items())}}

    # stages -------------------------------------------------------------------------------------
    def share(self, obj: Any) -> Any:
        return ray.put(obj)

    def batch_size(self, stage: Stage, total: int | None) -> int:
        """Items per task: the stage's batch size, smaller where `total` items would not give every
        worker IN_FLIGHT_PER_WORKER batches."""
        size = max(1, int(stage.batch_size))
        if total:
            size = min(size, -(-total // (IN_FLIGHT_PER_WORKER * self.parallelism(stage.num_cpus))))
        return max(1, size)

    def map(self, stage: Stage, items: Iterable[Any], total: int | None = None) -> Iterator[tuple[int, Any]]:
        what = type(stage).__name__
        token = self._tokens.setdefault(stage, uuid.uuid4().hex)
        stage_ref = ray.put(stage)
        run = _run_batch.options(num_cpus=stage.num_cpus, max_retries=self.options.max_retries,
                                 retry_exceptions=False)
        size = self.batch_size(stage, total)
        limit = IN_FLIGHT_PER_WORKER * self.parallelism(stage.num_cpus)
        source = iter(enumerate(items))
        in_flight: dict[ray.ObjectRef, list[int]] = {}

        def submit() -> bool:
            batch = [x for _, x in zip(range(size), source)]
            if not batch:
                return False
            in_flight[run.remote(token, stage_ref, [item for _, item in batch])] = [i for i, _ in batch]
            return True

        try:
            while len(in_flight) < limit and submit():
                pass
            while in_flight:
                with _signals_as_raised():
                    done, _ = ray.wait(list(in_flight), num_returns=1)
                indices = in_flight.pop(done[0])
                try:
                    with _signals_as_raised():
                        results, node = ray.get(done[0])
                except RayError as e:
                    raise _as_pram_error(e, what) from None
                self.batches_per_node[node] += 1
                submit()
                yield from zip(indices, results)
        finally:
            for ref in in_flight:  # an error, or the caller stopped early (Ctrl-C): the rest is not needed
                ray.cancel(ref)

    # training -----------------------------------------------------------------------------------
    def train(self, loop: Callable[[Any], Any], config: Any, workers: int) -> Any:
        from ray.train import RunConfig, ScalingConfig
        from ray.train.torch import TorchTrainer
        if workers < 1:
            raise PramError(f"--workers must be >= 1, got {workers}")
        gpus = self.cluster_gpus()
        use_gpu = gpus >= workers
        cpus = self.cluster_cpus()
        if not use_gpu and cpus < workers:
            raise PramError(f"--workers {workers}: the Ray cluster has {cpus:g} CPUs (one per training worker)")
        inbox = _Inbox.remote()

        def per_worker(cfg: dict) -> None:
            out = cfg["loop"](_fetch_attributes(cfg["config"]))
            if ray.train.get_context().get_world_rank() == 0:
                ray.get(cfg["inbox"].put.remote(out))

        storage = tempfile.mkdtemp(prefix="pram-ray-train-")
        trainer = TorchTrainer(per_worker, train_loop_config={"loop": loop, "config": config, "inbox": inbox},
                               scaling_config=ScalingConfig(num_workers=workers, use_gpu=use_gpu),
                               run_config=RunConfig(name=f"pram-train-{int(time.time())}", storage_path=storage))
        try:
            with _signals_as_raised():
                trainer.fit()
        except RayError as e:
            raise _as_pram_error(e, "training") from None
        except Exception as e:  # Ray Train wraps a worker's error in its own
            cause = e.__cause__ or e
            while getattr(cause, "__cause__", None) is not None and not isinstance(cause, PramError):
                cause = cause.__cause__
            if isinstance(cause, PramError):
                raise PramError(str(cause)) from None
            raise
        finally:
            shutil.rmtree(storage, ignore_errors=True)  # Ray Train's run state: nothing pram needs
        try:
            return ray.get(inbox.get.remote(), timeout=60)
        except GetTimeoutError:
            raise PramError("training on Ray: rank 0 returned nothing") from None
        finally:
            ray.kill(inbox)
