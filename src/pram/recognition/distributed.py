"""Training on an engine's workers (`pram train --engine ray --workers N`), and the process group's sums.

The driver makes the training data as a local run does (train.prepare_data), shares it with the workers
and sends them the recognizer files of WORK it has (recognizer.pt, the bar a new model must pass, and
recognizer_last.pt, to resume). Every worker runs the same training (train.run_training: a TrainingRun,
each process on its share of every batch, DDP) in one torch.distributed process group, in a scratch WORK
of its own; rank 0 returns the files its run wrote, and the driver writes them into WORK, so that WORK
ends as after a local run, with "engine" and "workers" in training_summary.json. Nothing of WORK needs
to be on a path the workers see.
"""
from __future__ import annotations

import dataclasses
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import torch

from .. import PramError
from ..config import TrainConfig
from ..io_utils import atomic_path, write_json
from ..work import WorkDir


def process_group() -> tuple[int, int]:
    """(rank, world size) of this process in its torch.distributed process group; (0, 1) outside one."""
    import torch.distributed as dist
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def all_sum(values: list[float], device: torch.device) -> list[float]:
    """The values summed over the process group (float64)."""
    import torch.distributed as dist
    t = torch.tensor(values, dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return t.tolist()


def training_files(work: WorkDir) -> list[Path]:
    """The files of WORK a training run reads or writes (the previous ones included)."""
    paths = [work.recognizer, work.recognizer_last, work.training_summary, work.training_curves]
    return paths + [p.with_name(p.name + ".prev") for p in (work.recognizer, work.recognizer_last)]


@dataclass
class TrainingJob:
    """What every worker needs: the run's steps (train.run_training), the configuration, the options
    (without the engine), the training data (or the engine's handle of it), the recognizer files of WORK
    by name, and WORK's path (for messages)."""
    run: Callable[..., dict[str, Any]]
    cfg: TrainConfig
    opts: Any
    prepared: Any
    files: dict[str, bytes]
    origin: str


def run_training_worker(job: TrainingJob) -> dict[str, Any] | None:
    """One process of the group: the training in a scratch WORK; rank 0 returns its files and summary."""
    rank, _ = process_group()
    with tempfile.TemporaryDirectory(prefix="pram-train-") as tmp:
        work = WorkDir(tmp)
        for name, data in job.files.items():
            (work.root / name).write_bytes(data)
        device = torch.device(job.opts.device or ("cuda" if torch.cuda.is_available() else "cpu"))
        try:
            summary = job.run(work, job.cfg, job.opts, job.prepared, device)
        except PramError as e:
            raise PramError(str(e).replace(tmp, job.origin)) from None
        if rank != 0:
            return None
        names = {p.name for p in training_files(work)}
        files = {p.name: p.read_bytes() for p in work.root.iterdir() if p.name in names and p.is_file()}
        return {"files": files, "summary": summary}


def train_on_engine(work: WorkDir, cfg: TrainConfig, opts: Any, prepared: Any,
                    run: Callable[..., dict[str, Any]]) -> dict[str, Any]:
    """Train on the engine's workers (opts.engine, its --workers of them, 1 by default), each running
    `run`; WORK's files as a local run leaves them. Returns the summary (training_summary.json)."""
    engine = opts.engine
    workers = engine.options.workers or 1
    if opts.on_eval is not None:
        raise PramError("an on_eval hook runs in this process: train on the local engine")
    if cfg.batch_size < workers:
        raise PramError(f"--workers {workers}: more workers than samples in a batch (train.batch_size "
                        f"{cfg.batch_size})")
    files = {p.name: p.read_bytes() for p in (work.recognizer, work.recognizer_last) if p.is_file()}
    job = TrainingJob(run, cfg, dataclasses.replace(opts, engine=None, progress=False), engine.share(prepared),
                      files, str(work.root))
    out = engine.train(run_training_worker, job, workers)
    if not isinstance(out, dict) or "summary" not in out:
        raise PramError("training on the engine's workers returned no result")
    for name, data in out["files"].items():
        if name == work.training_summary.name:
            continue
        with atomic_path(work.root / name) as tmp:
            tmp.write_bytes(data)
    # "workers": the process group's size as rank 0 saw it
    summary = {**out["summary"], "recognizer": str(work.recognizer), "curves": str(work.training_curves),
               "engine": engine.name}
    write_json(work.training_summary, summary)
    return summary
