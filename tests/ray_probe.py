"""What a test asks a running Ray cluster, from inside its namespace (tests/raynet.py `RayCluster.probe`).

    python tests/ray_probe.py ADDRESS nodes
        -> {"nodes": [{"node_id", "ip", "head", "cpus"}, ...]}
    python tests/ray_probe.py ADDRESS busy-worker [--timeout S] [--min-age S] [--driver-pid PID] [--name F]
        -> {"pid", "node_id", "job_id", "attempt", "age_s"}: the worker process that has been running a task
           of function F (default _run_batch) for --min-age seconds, for the job of the driver PID (`pram ...
           --engine ray`), on a node that is not the head; an error after --timeout
    python tests/ray_probe.py ADDRESS task-attempts [--name _run_batch]
        -> {"tasks": N, "retried": M, "max_attempt": K}: the tasks of that function in the cluster's task
           events (GCS), and how many of them ran more than once

One JSON line on stdout. The answers come from Ray's own tables in the GCS (nodes, jobs, task events),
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


def _task_attempts() -> dict[tuple[bytes, int], dict]:
    """(task id, attempt) -> {"name", "job", "node", "pid", "states": {status: ns}} from the GCS's task
    events (the workers report them about every second); an attempt's events may come in several entries."""
    out: dict[tuple[bytes, int], dict] = {}
    for raw in state._connect_and_get_accessor().get_task_events():
        ev = gcs_pb2.TaskEvents.FromString(raw)
        a = out.setdefault((ev.task_id, ev.attempt_number), {"name": "", "job": "", "node": "", "pid": 0,
                                                              "states": {}})
        if ev.HasField("task_info"):
            a["name"] = ev.task_info.func_or_class_name
        if ev.job_id:
            a["job"] = ev.job_id.hex()
        if ev.HasField("state_updates"):
            u = ev.state_updates
            a["node"] = u.node_id.hex() if u.node_id else a["node"]
            a["pid"] = u.worker_pid or a["pid"]
            a["states"].update(dict(u.state_ts_ns))
    names = {}
    for (task, _), a in out.items():  # the name may come with one attempt's events only
        names[task] = names.get(task) or a["name"]
    for (task, _), a in out.items():
        a["name"] = names[task]
    return out


def busy_worker(timeout: float, min_age: float, driver_pid: int | None, name: str) -> dict:
    """The worker process running a task of `name` for the driver's job on a node that is not the head,
    running it for min_age seconds at least."""
    heads = {n["node_id"] for n in _nodes() if n["head"]}
    own_job = ray.get_runtime_context().get_job_id()
    running, done = common_pb2.TaskStatus.RUNNING, (common_pb2.TaskStatus.FINISHED, common_pb2.TaskStatus.FAILED)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        jobs = {j["JobID"] for j in state.job_table()
                if not j.get("IsDead") and driver_pid in (None, j.get("DriverPid")) and j["JobID"] != own_job}
        now_ns = time.time_ns()
        for (_, attempt), a in _task_attempts().items():
            if (not a["name"].endswith(name) or a["job"] not in jobs or a["node"] in heads or not a["pid"]
                    or running not in a["states"] or any(d in a["states"] for d in done)):
                continue
            age = (now_ns - a["states"][running]) / 1e9
            if age < min_age:
                continue
            try:
                os.kill(a["pid"], 0)
            except ProcessLookupError:
                continue
            return {"pid": a["pid"], "node_id": a["node"], "job_id": a["job"], "attempt": attempt, "age_s": age}
        time.sleep(0.25)
    raise SystemExit(f"no task of {name} running for {min_age:g} s on a non-head node within {timeout:g} s")


def task_attempts(name: str) -> dict:
    per_task: dict[bytes, int] = {}
    for (task, attempt), a in _task_attempts().items():
        if a["name"].endswith(name):
            per_task[task] = max(per_task.get(task, 0), attempt)
    return {"tasks": len(per_task), "retried": sum(a > 0 for a in per_task.values()),
            "max_attempt": max(per_task.values(), default=0)}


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
            out = busy_worker(a.timeout, a.min_age, a.driver_pid, a.name)
        else:
            out = task_attempts(a.name)
    finally:
        ray.shutdown()
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
