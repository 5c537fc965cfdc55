"""What a test asks a running Ray cluster, from inside its namespace (tests/raynet.py `RayCluster.probe`).

    python tests/ray_probe.py ADDRESS nodes
        -> {"nodes": [{"node_id", "ip", "head", "cpus"}, ...]}
    python tests/ray_probe.py ADDRESS busy-worker [--timeout S] [--min-age S] [--driver-pid PID]
        -> {"pid", "node_id", "job_id", "age_s"}: a live worker process of another running job (the one of
           the driver PID: `pram ... --engine ray`) on a node that is not the head, alive for at least --min-age seconds (its model loaded, a task
           of it running); an error after --timeout
    python tests/ray_probe.py ADDRESS task-attempts [--name _run_batch]
        -> {"tasks": N, "retried": M, "max_attempt": K}: the tasks of that function in the cluster's task
           events (GCS), and how many of them ran more than once

One JSON line on stdout. The answers come from Ray's own tables in the GCS (nodes, workers, task events),
read with ray's private state accessor: the tests use Ray's state, not a guess from process names.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import ray
from ray._private.state import state
from ray.core.generated import common_pb2, gcs_pb2


def _nodes() -> list[dict]:
    out = []
    for n in ray.nodes():
        if n.get("Alive"):
            res = n.get("Resources", {})
            out.append({"node_id": n["NodeID"], "ip": n["NodeManagerAddress"],
                        "head": "node:__internal_head__" in res, "cpus": res.get("CPU", 0)})
    return out


def _workers() -> list[gcs_pb2.WorkerTableData]:
    accessor = state._connect_and_get_accessor()
    return [gcs_pb2.WorkerTableData.FromString(w) for w in accessor.get_worker_table()]


def busy_worker(timeout: float, min_age: float, driver_pid: int | None) -> dict:
    own_job = ray.get_runtime_context().get_job_id()
    heads = {n["node_id"] for n in _nodes() if n["head"]}
    deadline = time.monotonic() + timeout
    first_seen: dict[int, float] = {}
    while time.monotonic() < deadline:
        now = time.monotonic()
        running = {j["JobID"] for j in state.job_table()
                   if not j.get("IsDead") and driver_pid in (None, j.get("DriverPid"))}
        for w in _workers():
            if not w.is_alive or w.worker_type != common_pb2.WORKER or w.pid <= 0:
                continue
            node = w.worker_address.node_id.hex()
            job = w.job_id.hex() if w.job_id else ""
            if node in heads or not job or job == own_job or job not in running:
                continue
            first_seen.setdefault(w.pid, now)
            if now - first_seen[w.pid] >= min_age:
                try:
                    os.kill(w.pid, 0)
                except ProcessLookupError:
                    continue
                return {"pid": w.pid, "node_id": node, "job_id": job, "age_s": now - first_seen[w.pid]}
        time.sleep(0.25)
    raise SystemExit(f"no busy worker on a non-head node within {timeout:g} s")


def task_attempts(name: str) -> dict:
    accessor = state._connect_and_get_accessor()
    names: dict[bytes, str] = {}
    attempts: dict[bytes, int] = {}
    for raw in accessor.get_task_events():  # one entry per attempt of a task; its info comes with one of them
        ev = gcs_pb2.TaskEvents.FromString(raw)
        if ev.HasField("task_info"):
            names[ev.task_id] = ev.task_info.func_or_class_name
        attempts[ev.task_id] = max(attempts.get(ev.task_id, 0), ev.attempt_number)
    per_task = [attempts[t] for t, n in names.items() if n.endswith(name)]
    return {"tasks": len(per_task), "retried": sum(a > 0 for a in per_task),
            "max_attempt": max(per_task, default=0)}


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("address")
    p.add_argument("what", choices=["nodes", "busy-worker", "task-attempts"])
    p.add_argument("--timeout", type=float, default=120.0)
    p.add_argument("--min-age", type=float, default=3.0)
    p.add_argument("--name", default="_run_batch")
    p.add_argument("--driver-pid", type=int, default=None)
    a = p.parse_args(argv)
    ray.init(address=a.address, logging_level="ERROR", log_to_driver=False)
    try:
        if a.what == "nodes":
            out = {"nodes": _nodes()}
        elif a.what == "busy-worker":
            out = busy_worker(a.timeout, a.min_age, a.driver_pid)
        else:
            out = task_attempts(a.name)
    finally:
        ray.shutdown()
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
