"""What the benchmarks share: the machine line of their results, and phases run in child processes
(each with its own peak RSS and log).

Imported as `from _common import machine` (a benchmark puts its own folder on sys.path first, so that
this works when it is run as a script and when the tests load it from its file).

A benchmark that runs phases in children calls `run_child(__file__, KIND, ARGS, RESULT, LOG)`; its
`main` hands `SCRIPT _child KIND RESULT ARGS...` to `child_main(argv, kinds)`. Kind "cli" is `pram
ARGS...`, "localize" is `localize_child(WORK, DATASET[, ENGINE_JSON])`; a benchmark adds its own kinds.
"""
from __future__ import annotations

import contextlib
import datetime
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, Iterator

from pram.memory import peak_rss_mb  # noqa: F401  (the benchmarks' children report it)


class BenchError(Exception):
    """Bad input or a failed phase: one line for the user."""


@contextlib.contextmanager
def one_line_errors(script: str, interrupted: str) -> Iterator[None]:
    """A BenchError or pram's PramError (bad input: a missing dataset, a foreign map) inside: exit with
    `SCRIPT: error: MESSAGE`; Ctrl-C: `SCRIPT: interrupted (INTERRUPTED)`."""
    from pram import PramError
    try:
        yield
    except (BenchError, PramError) as e:
        sys.exit(f"{script}: error: {e}")
    except KeyboardInterrupt:
        sys.exit(f"{script}: interrupted ({interrupted})")


SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def shared_datasets() -> list[Path]:
    """The dataset folders of ../shared/data (those with a mapping.txt), sorted; BenchError if it is absent."""
    if not SHARED_DATA.is_dir():
        raise BenchError(f"no datasets given and {SHARED_DATA} is absent")
    return sorted(p for p in SHARED_DATA.iterdir() if (p / "mapping.txt").is_file())


def comma_separated_ints(text: str, flag: str, what: str = "numbers") -> list[int]:
    """The distinct numbers of 'a,b,c', sorted; BenchError if one is not a number, none is given or one
    is < 1."""
    try:
        values = sorted({int(s) for s in text.split(",") if s.strip()})
    except ValueError:
        raise BenchError(f"{flag} takes comma-separated {what}, not {text!r}") from None
    if not values:
        raise BenchError(f"{flag} names no number")
    if values[0] < 1:
        raise BenchError(f"{flag} takes numbers >= 1, not {text!r}")
    return values


def machine() -> str:
    """'x86_64, 2 cores, Python 3.11.2, no GPU' ('CUDA' when torch sees a GPU)."""
    try:
        import torch
        gpu = "CUDA" if torch.cuda.is_available() else "no GPU"
    except ImportError:
        gpu = "no GPU"
    return f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, {gpu}"


def write_results(json_path: str | Path, script: str, argv: list[str], table_md: str, fields: dict,
                  md_tail: str = "") -> dict:
    """OUT.json ({"command", "machine", "date", **fields}) and OUT's .md (those three lines, the table,
    md_tail); the record."""
    cmd = f"python benchmarks/{script} " + " ".join(shlex.quote(a) for a in argv)
    record = {"command": cmd, "machine": machine(),
              "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="minutes"), **fields}
    out = Path(json_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=1) + "\n")
    out.with_suffix(".md").write_text(f"Command: `{cmd}`  \nMachine: {record['machine']}  \nDate: {record['date']}"
                                      f"\n\n{table_md}\n{md_tail}")
    return record


def localize_child(work: str, dataset: str, engine_json: str = "{}") -> dict:
    """PRAM on the dataset's queries with the WORK's configuration, on the engine of `engine_json`
    (pram.engine.base.EngineOptions fields; {}: the local engine): METRICS.json without the failures, and
    the peak RSS of the localization alone (`localization_peak_rss_mb`, what `pram localize` holds: taken
    before the evaluation-only recognition precision, which loads every labelled reference point)."""
    from pram.datasets.layout import load_datasets
    from pram.engine.base import EngineOptions
    from pram.engine.choose import engine_for
    from pram.pipeline import localize_and_evaluate, recognition_precision_on_queries
    from pram.work import WorkDir
    wd = WorkDir(work)
    datasets, cfg = load_datasets([dataset]), wd.config()
    with engine_for(EngineOptions(**json.loads(engine_json))) as engine:
        metrics, results, loc = localize_and_evaluate(wd, datasets, cfg, precision=False, engine=engine)
    localization_rss = peak_rss_mb()
    metrics["recognition_precision_at_1"] = recognition_precision_on_queries(loc, results, datasets, cfg, wd)
    return {"metrics": {k: v for k, v in metrics.items() if k != "failures"},
            "localization_peak_rss_mb": localization_rss}


def child_main(argv: list[str], kinds: dict[str, Callable[..., dict]] | None = None) -> int:
    """`SCRIPT _child KIND RESULT.json ARGS...`: one phase; RESULT.json gets its outcome and peak RSS."""
    kind, result, rest = argv[0], Path(argv[1]), argv[2:]
    out: dict = {}
    if kind == "cli":
        from pram.cli import main as pram_main
        code = pram_main(rest)
    else:
        import logging
        logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
        out = {"localize": localize_child, **(kinds or {})}[kind](*rest)
        code = 0
    if code == 0:
        from pram.io_utils import write_json
        write_json(result, {**out, "peak_rss_mb": peak_rss_mb()})
    return code


def run_child(script: str | Path, kind: str, args: list[str], result: Path, log: Path) -> dict:
    """Run one phase (`script _child kind result args...`) in a child process, its output to log; its
    result dict with wall_seconds and rusage_maxrss_mb. BenchError naming the log's last line if it fails."""
    result.unlink(missing_ok=True)
    for folder in (result.parent, log.parent):
        folder.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, str(Path(script).resolve()), "_child", kind, str(result), *args]
    t0 = time.perf_counter()
    with open(log, "w") as f:
        p = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(p.pid, 0)
        p.returncode = os.waitstatus_to_exitcode(status)
    if p.returncode != 0 or not result.is_file():
        lines = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
        raise BenchError(f"{log.stem} failed (exit {p.returncode}): {lines[-1] if lines else 'no output'} "
                         f"(log: {log})")
    r = json.loads(result.read_text())
    r["wall_seconds"] = time.perf_counter() - t0
    r["rusage_maxrss_mb"] = usage.ru_maxrss / 1024
    return r


def frame_number(name: str) -> int | None:
    """The last number in an image's file name (frame-000123.color.jpg: 123), None without one."""
    import re
    digits = re.findall(r"\d+", Path(name).name)
    return int(digits[-1]) if digits else None


def query_block_frames(ds, block: int) -> list[str]:
    """Every frame with a GT pose and camera of the dataset's query blocks (frame number // block equal
    to a listed query's), mapping images left out, in frame order: the queries of `--query-blocks`."""
    blocks = {frame_number(q) // block for q in ds.queries if frame_number(q) is not None}
    mapping = set(ds.mapping)
    return sorted((n for n in ds.poses if n not in mapping and n in ds.cameras
                   and frame_number(n) is not None and frame_number(n) // block in blocks),
                  key=lambda n: (frame_number(n), n))


def query_block_datasets(datasets, block: int, work: Path | None = None):
    """The datasets with every frame of their query blocks as queries (query_block_frames); with `work`
    the list is written to WORK/query_blocks.txt (prefixed names) and WORK/query_blocks_with_intrinsics.txt."""
    import dataclasses
    out, lines, lines_k = [], [], []
    for ds in datasets:
        frames = query_block_frames(ds, block)
        out.append(dataclasses.replace(ds, queries=frames))
        lines += [ds.prefix + n for n in frames]
        lines_k += [f"{ds.prefix}{n} {ds.cameras[n].line()}" for n in frames]
    if work is not None:
        (work / "query_blocks.txt").write_text("\n".join(lines) + "\n")
        (work / "query_blocks_with_intrinsics.txt").write_text("\n".join(lines_k) + "\n")
    return out
