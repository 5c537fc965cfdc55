"""Load test of `pram serve` on loopback: sustained load, 4x overload, recovery; bounded in time and count.

    python benchmarks/load.py WORK DATASET [--clients 1 2] [--duration 60] [--max-requests 300] [--json OUT]

Starts `pram serve WORK` on a free 127.0.0.1 port, then in one run:
1. the reference poses: every query of DATASET localized in this process (Localizer.from_work +
   read_image + localize, what `pram localize` does); then, after a warm-up, --paired images
   localized alternately in this process and by the service (same machine load): the p50 ratio;
2. for each --clients N: N closed-loop clients cycling over the queries until --duration seconds or
   --max-requests requests; every answered pose is compared with the reference (identical floats);
3. overload: requests arriving open-loop at --overload x the best sustained throughput for
   --overload-duration seconds (at most --max-requests): the service must shed with 503 + Retry-After;
4. recovery: one closed-loop client again, no restart.
Prints a markdown table: throughput, p50 / p95 / p99 latency, errors by kind, pose mismatches and the
server's RSS at the start and the end of each phase, and the throughput of 2 clients over 1 client
(the service's target on 2 workers of one torch thread each: >= 1.6 x).
--json OUT writes {"phases": [{"name", "clients", "throughput_rps", "p50_ms", "p95_ms", "p99_ms",
"errors", "mismatches", ...}], "throughput_ratio_2_to_1", "server": {workers, torch_threads, ...}}
with the table's phase names (sustained, one per --clients value; overload; recovery).
"""
from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pram import PramError
from pram.client import PramClient, ServiceError


@dataclass
class Phase:
    name: str
    clients: str
    num_clients: int | None = None  # closed-loop clients (None: open loop)
    latencies_ms: list[float] = field(default_factory=list)  # answered (200) requests
    errors: Counter = field(default_factory=Counter)
    requests: int = 0
    localized: int = 0
    mismatches: int = 0
    retry_after_ok: bool = True
    wall_s: float = 0.0
    rss_start_mb: float = 0.0
    rss_end_mb: float = 0.0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def record(self, name: str, answer: dict | None, error: str | None, ms: float, expected: dict,
               retry_after: float | None = None) -> None:
        with self.lock:
            self.requests += 1
            if error is not None:
                self.errors[error] += 1
                if error == "503 overloaded" and not retry_after:
                    self.retry_after_ok = False
                return
            self.latencies_ms.append(ms)
            ref = expected[name]
            same = answer["success"] == ref["success"] and (
                not ref["success"] or (answer["qvec"] == ref["qvec"] and answer["tvec"] == ref["tvec"]))
            self.mismatches += not same
            self.localized += bool(answer["success"])

    @property
    def throughput_rps(self) -> float:
        return len(self.latencies_ms) / self.wall_s if self.wall_s > 0 else 0.0

    def percentile_ms(self, q: float) -> float | None:
        return float(np.percentile(self.latencies_ms, q)) if self.latencies_ms else None

    def to_json(self) -> dict:
        return {"name": self.name, "clients": self.num_clients, "load": self.clients,
                "requests": self.requests, "answered": len(self.latencies_ms), "localized": self.localized,
                "throughput_rps": self.throughput_rps, "p50_ms": self.percentile_ms(50),
                "p95_ms": self.percentile_ms(95), "p99_ms": self.percentile_ms(99),
                "errors": int(sum(self.errors.values())), "errors_by_kind": dict(sorted(self.errors.items())),
                "mismatches": self.mismatches, "retry_after_ok": self.retry_after_ok, "wall_s": self.wall_s,
                "rss_start_mb": self.rss_start_mb, "rss_end_mb": self.rss_end_mb}

    def row(self) -> list[str]:
        lat = np.array(self.latencies_ms) if self.latencies_ms else np.array([np.nan])
        errs = ", ".join(f"{k}: {v}" for k, v in sorted(self.errors.items())) or "none"
        return [self.name, self.clients, str(self.requests), f"{self.throughput_rps:.2f}",
                f"{np.percentile(lat, 50):.0f}", f"{np.percentile(lat, 95):.0f}", f"{np.percentile(lat, 99):.0f}",
                errs, str(self.mismatches), f"{self.rss_start_mb:.0f} -> {self.rss_end_mb:.0f}"]


HEADER = ["phase", "clients", "requests", "answered / s", "p50 ms", "p95 ms", "p99 ms", "errors by kind",
          "pose mismatches", "server RSS MB"]


def rss_mb(pid: int) -> float:
    for ln in Path(f"/proc/{pid}/status").read_text().splitlines():
        if ln.startswith("VmRSS:"):
            return int(ln.split()[1]) / 1024
    return float("nan")


def queries(dataset: Path) -> list[tuple[str, Path, str]]:
    out = []
    for ln in (dataset / "queries_with_intrinsics.txt").read_text().splitlines():
        if ln.strip() and not ln.startswith("#"):
            name, cam = ln.split(maxsplit=1)
            out.append((name, dataset / "images" / name, cam))
    if not out:
        raise PramError(f"{dataset} lists no queries")
    return out


def start_server(work: Path, workers: int, queue: int, log: Path, torch_threads: int = 0
                 ) -> tuple[subprocess.Popen, str]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cmd = [sys.executable, "-m", "pram", "serve", str(work), "--host", "127.0.0.1", "--port", str(port),
           "--workers", str(workers), "--queue", str(queue), "--torch-threads", str(torch_threads)]
    proc = subprocess.Popen(cmd, stdout=open(log, "w"), stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise PramError(f"pram serve exited with {proc.returncode}: see {log}")
        try:
            with urllib.request.urlopen(url + "/healthz", timeout=2):
                return proc, url
        except OSError:
            time.sleep(0.3)
    proc.terminate()
    raise PramError("pram serve did not come up in 180 s")


def single_localize(loc, item) -> tuple[dict, float]:
    """What `pram localize` does for one query: read the image, localize it. (pose, ms)"""
    from pram.geometry import parse_camera
    from pram.io_utils import read_image
    _, path, cam = item
    t0 = time.perf_counter()
    r = loc.localize(read_image(path), parse_camera(cam))
    ms = (time.perf_counter() - t0) * 1000
    return {"success": bool(r.success), "qvec": [float(v) for v in r.qvec] if r.success else None,
            "tvec": [float(v) for v in np.asarray(r.t).reshape(3)] if r.success else None}, ms


def paired(loc, client, items, count: int, expected: dict) -> tuple[list[float], list[float], int]:
    """Single-image localization and a service request on the same image, alternated, so that both
    see the same machine load: (single ms, service ms, pose mismatches)."""
    single, service, mismatches = [], [], 0
    for i in range(count):
        item = items[i % len(items)]
        ref, ms = single_localize(loc, item)
        single.append(ms)
        t0 = time.perf_counter()
        a = client.localize(item[1], item[2])
        service.append((time.perf_counter() - t0) * 1000)
        mismatches += (a["success"], a["qvec"], a["tvec"]) != (ref["success"], ref["qvec"], ref["tvec"])
    return single, service, mismatches


def one_request(client: PramClient, item, phase: Phase, expected: dict) -> None:
    name, path, cam = item
    t0 = time.perf_counter()
    try:
        answer = client.localize(path, cam)
        phase.record(name, answer, None, (time.perf_counter() - t0) * 1000, expected)
    except ServiceError as e:
        phase.record(name, None, f"{e.status} {e.kind}", 0.0, expected, e.retry_after)
    except PramError as e:  # "cannot reach URL: reason"
        phase.record(name, None, "connection: " + str(e).split(client.url + ": ", 1)[-1][:60], 0.0, expected)


def closed_loop(client, items, clients: int, duration: float, max_requests: int, expected, phase: Phase) -> None:
    counter = iter(range(max_requests))
    lock = threading.Lock()
    end = time.monotonic() + duration

    def run(offset: int) -> None:
        while time.monotonic() < end:
            with lock:
                i = next(counter, None)
            if i is None:
                return
            one_request(client, items[(i + offset) % len(items)], phase, expected)
    t0 = time.perf_counter()
    threads = [threading.Thread(target=run, args=(k * 7,)) for k in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    phase.wall_s = time.perf_counter() - t0


def open_loop(client, items, rate: float, duration: float, max_requests: int, expected, phase: Phase,
              max_threads: int = 64) -> None:
    """Arrivals every 1/rate s whatever the answers (a client that waits for nothing)."""
    active = threading.BoundedSemaphore(max_threads)
    threads = []
    t0 = time.perf_counter()
    for i in range(max_requests):
        due = t0 + i / rate
        if due - t0 > duration:
            break
        time.sleep(max(0.0, due - time.perf_counter()))
        if not active.acquire(timeout=30):
            break

        def run(item=items[i % len(items)]):
            try:
                one_request(client, item, phase, expected)
            finally:
                active.release()
        t = threading.Thread(target=run)
        t.start()
        threads.append(t)
    for t in threads:
        t.join()
    phase.wall_s = time.perf_counter() - t0


def throughput_ratio(phases: list[Phase], more: int = 2, fewer: int = 1) -> float | None:
    """Throughput of the sustained phase with `more` clients over the one with `fewer` (None: not run)."""
    by = {p.num_clients: p.throughput_rps for p in phases if p.name == "sustained"}
    if more not in by or fewer not in by or by[fewer] <= 0:
        return None
    return by[more] / by[fewer]


def markdown(rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(HEADER) + " |", "|" + "---|" * len(HEADER)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("work", type=Path)
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--clients", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--workers", type=int, default=0, help="pram serve --workers (0: its default)")
    ap.add_argument("--queue", type=int, default=8, help="pram serve --queue")
    ap.add_argument("--duration", type=float, default=60.0, help="seconds per sustained phase, at most")
    ap.add_argument("--max-requests", type=int, default=300, help="requests per phase, at most")
    ap.add_argument("--overload", type=float, default=4.0, help="overload arrival rate / sustained throughput")
    ap.add_argument("--overload-duration", type=float, default=20.0)
    ap.add_argument("--recovery-requests", type=int, default=20)
    ap.add_argument("--paired", type=int, default=30, help="images localized both ways, alternated")
    ap.add_argument("--queries", type=int, default=0, help="use only the first N queries (0: all)")
    ap.add_argument("--torch-threads", type=int, default=0,
                    help="pram serve --torch-threads (0: its default, cores // workers)")
    ap.add_argument("--log", type=Path, default=Path("load-server.log"))
    ap.add_argument("--json", type=Path, default=None, metavar="OUT", help="also write the phases as JSON")
    args = ap.parse_args()
    if args.duration <= 0 or args.max_requests < 1 or args.overload <= 0 or args.overload_duration <= 0:
        ap.error("--duration, --overload and --overload-duration must be > 0 and --max-requests >= 1")
    if any(n < 1 for n in args.clients) or args.recovery_requests < 1 or args.paired < 1:
        ap.error("--clients, --recovery-requests and --paired must be >= 1")

    from pram.localization.localizer import Localizer
    items = queries(args.dataset)
    if args.queries > 0:
        items = items[: args.queries]
    print(f"{len(items)} queries of {args.dataset}; reference poses first", file=sys.stderr)
    loc = Localizer.from_work(args.work)
    single_localize(loc, items[0])  # warm-up
    expected = {item[0]: single_localize(loc, item)[0] for item in items}
    proc, url = start_server(args.work, args.workers, args.queue, args.log, args.torch_threads)
    client = PramClient(url, timeout=120)
    phases: list[Phase] = []
    try:
        health = client.health()
        # warm-up, not counted: every query once, by as many clients as the widest phase (each worker
        # thread grows its own allocator arena on first use)
        warm = Phase("warm-up", str(max(args.clients)))
        closed_loop(client, items, max(args.clients), args.duration, len(items), expected, warm)
        single_ms, service_ms, paired_mismatches = paired(loc, client, items, min(args.paired, args.max_requests),
                                                          expected)
        del loc
        rss0 = rss_mb(proc.pid)
        best_rate = 0.0
        for n in args.clients:
            p = Phase("sustained", str(n), n, rss_start_mb=rss_mb(proc.pid))
            closed_loop(client, items, n, args.duration, args.max_requests, expected, p)
            p.rss_end_mb = rss_mb(proc.pid)
            phases.append(p)
            best_rate = max(best_rate, p.throughput_rps)
            print(markdown([p.row()]).splitlines()[-1], file=sys.stderr)
        rate = args.overload * max(best_rate, 0.1)
        p = Phase("overload", f"open loop {args.overload:g}x = {rate:.1f}/s", rss_start_mb=rss_mb(proc.pid))
        open_loop(client, items, rate, args.overload_duration, args.max_requests, expected, p)
        p.rss_end_mb = rss_mb(proc.pid)
        phases.append(p)
        print(markdown([p.row()]).splitlines()[-1], file=sys.stderr)
        time.sleep(2.0)
        p = Phase("recovery", "1", 1, rss_start_mb=rss_mb(proc.pid))
        closed_loop(client, items, 1, args.duration, args.recovery_requests, expected, p)
        p.rss_end_mb = rss_mb(proc.pid)
        phases.append(p)
        rss1 = rss_mb(proc.pid)
        metrics = client.metrics()
    finally:
        proc.terminate()
        proc.wait(60)

    print(markdown([p.row() for p in phases]))
    total = sum(p.requests for p in phases)
    print()
    s50, v50 = float(np.median(single_ms)), float(np.median(service_ms))
    print(f"single image vs service, alternated on the same {len(single_ms)} images: single-image localize "
          f"(read_image + Localizer.localize in this process) p50 {s50:.0f} ms, service round trip p50 "
          f"{v50:.0f} ms = {v50 / s50:.2f} x; pose mismatches {paired_mismatches}")
    for p in phases:
        if p.name == "sustained":
            print(f"sustained, {p.clients} client(s): p50 {np.median(p.latencies_ms):.0f} ms = "
                  f"{np.median(p.latencies_ms) / s50:.2f} x single-image p50; "
                  f"{p.localized} of {len(p.latencies_ms)} answers localized")
    over = phases[-2]
    shed = over.errors.get("503 overloaded", 0)
    print(f"overload: {shed} of {over.requests} requests shed with 503 "
          f"({'all with' if over.retry_after_ok else 'NOT all with'} Retry-After); "
          f"recovery: {len(phases[-1].latencies_ms)} of {phases[-1].requests} answered, "
          f"errors {dict(phases[-1].errors) or 'none'}")
    print(f"server RSS {rss0:.0f} MB after warm-up -> {rss1:.0f} MB after {total} more requests "
          f"({100 * (rss1 - rss0) / rss0:+.1f} %); pose mismatches {sum(p.mismatches for p in phases)}")
    errs = [ln for ln in metrics.splitlines() if ln.startswith("pram_errors_total")]
    print("server /metrics errors: " + ("; ".join(errs) or "none"))
    ratio = throughput_ratio(phases)
    if ratio is not None:
        print(f"throughput 2 clients / 1 client: {ratio:.2f} x on {health.get('workers')} worker(s) of "
              f"{health.get('torch_threads')} torch thread(s) (target >= 1.6 x)")
    if args.json is not None:
        from pram.io_utils import write_json
        write_json(args.json, {
            "phases": [p.to_json() for p in phases],
            "throughput_ratio_2_to_1": ratio,
            "server": {"workers": health.get("workers"), "queue_size": health.get("queue_size"),
                       "torch_threads": health.get("torch_threads"), "rss_after_warmup_mb": rss0,
                       "rss_end_mb": rss1},
            "overload_factor": args.overload, "overload_rate_rps": rate,
            "single_p50_ms": s50, "service_p50_ms": v50, "paired_mismatches": paired_mismatches,
            "queries": len(items)})
        print(f"wrote {args.json}")

if __name__ == "__main__":
    main()
