"""The Ray engine (issue 34) on a real Ray, never a mock: two-node clusters started with `ray start
--head` / `ray start --address` (tests/raynet.py), each with its driver in a network namespace of the
test's own, on the temple set of ../shared/data.

What "the same map" means here: the same landmarks (labels of every labelled point), the same 3D points and
VRFs, and xyz and descriptors within MAP_TOLERANCE of the local engine's, which is what two local runs
differ by: nothing. Two local runs with the same thread count give byte-identical map.h5 files here, and
every process of these tests runs one thread (a Ray worker runs as many as its task's CPUs, one); a local
run with two threads instead gave the same landmarks and points, xyz equal and descriptors within 6.1e-5
(measured on the temple subset of `temple` below).
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import shared_dataset
from raynet import RayCluster, netns_unavailable, ray_unavailable, child_env

ROOT = Path(__file__).resolve().parents[1]
TEMPLE = "temple-hemisphere"
# two local runs (OMP_NUM_THREADS=1) give byte-identical maps; the Ray engine's is held to the same bar
MAP_TOLERANCE = {"xyz": 0.0, "descriptors": 0.0}


# the data ------------------------------------------------------------------------------------
def temple_subset(dst: Path, n_map: int, n_query: int) -> Path:
    """The first n_map mapping and n_query query images of the temple set as a dataset of its own (the
    images and gt/ linked, the lists cut)."""
    src = shared_dataset(TEMPLE)
    dst.mkdir(parents=True)
    for d in ("images", "gt"):
        (dst / d).symlink_to(src / d, target_is_directory=True)
    mapping = (src / "mapping.txt").read_text().split()[:n_map]
    queries = (src / "queries.txt").read_text().split()[:n_query]
    intrinsics = {ln.split()[0]: ln for ln in (src / "queries_with_intrinsics.txt").read_text().splitlines() if ln.strip()}
    (dst / "mapping.txt").write_text("\n".join(mapping) + "\n")
    (dst / "queries.txt").write_text("\n".join(queries) + "\n")
    (dst / "queries_with_intrinsics.txt").write_text("\n".join(intrinsics[q] for q in queries) + "\n")
    return dst


def pram_local(*args, timeout: float = 1800) -> subprocess.CompletedProcess:
    """`python -m pram ARGS` with the local engine, in this network namespace (Ray is not involved)."""
    r = subprocess.run([sys.executable, "-m", "pram", *map(str, args)], capture_output=True, text=True,
                       env=child_env(), timeout=timeout)
    assert r.returncode == 0, f"pram {' '.join(map(str, args))} failed ({r.returncode}):\n{r.stderr[-4000:]}"
    return r


def ok(r: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    assert r.returncode == 0, f"{' '.join(r.args[-12:])} failed ({r.returncode}):\n{r.stdout[-2000:]}\n{r.stderr[-5000:]}"
    return r


def map_of(work: Path) -> dict:
    from pram.mapfile import load_map
    m = load_map(work / "map.h5")
    stats = json.loads((work / "map_stats.json").read_text())
    return {"map": m, "stats": stats}


def assert_same_map(a: Path, b: Path) -> None:
    """The map of WORK b is the map of WORK a: landmarks, points, VRFs; xyz and descriptors within
    MAP_TOLERANCE."""
    ma, mb = map_of(a), map_of(b)
    A, B = ma["map"], mb["map"]
    assert A.num_landmarks == B.num_landmarks
    assert A.num_points == B.num_points and A.num_points_kept == B.num_points_kept
    assert A.landmarks_id == B.landmarks_id  # the label of every labelled reference point
    np.testing.assert_array_equal(A.point_landmark, B.point_landmark)
    assert A.vrf_image_names == B.vrf_image_names
    np.testing.assert_allclose(A.xyz, B.xyz, rtol=0, atol=MAP_TOLERANCE["xyz"])
    np.testing.assert_allclose(A.descriptors.astype(np.float32), B.descriptors.astype(np.float32), rtol=0,
                               atol=MAP_TOLERANCE["descriptors"])
    for k in ("num_landmarks", "points3d_kept", "points3d_stored"):
        if k in ma["stats"]:
            assert ma["stats"][k] == mb["stats"][k], k
    assert A.map_id == B.map_id


def read_poses(path: Path) -> dict[str, np.ndarray]:
    out = {}
    for ln in path.read_text().splitlines():
        if ln.strip() and not ln.startswith("#"):
            name, *v = ln.split()
            out[name] = np.array([float(x) for x in v])
    return out


# fixtures ------------------------------------------------------------------------------------
def _skip_without_ray_and_netns() -> None:
    why = ray_unavailable() or netns_unavailable()
    if why:
        pytest.skip(why)


@pytest.fixture(scope="module")
def temple(tmp_path_factory):
    return temple_subset(tmp_path_factory.mktemp("ray") / "temple", n_map=10, n_query=6)


@pytest.fixture(scope="module")
def local_work(temple, tmp_path_factory):
    """temple mapped and trained (a few steps) on the local engine: read-only."""
    _skip_without_ray_and_netns()
    work = tmp_path_factory.mktemp("ray") / "local"
    pram_local("map", temple, "--out", work)
    return work


@pytest.fixture(scope="module")
def cluster():
    _skip_without_ray_and_netns()
    with RayCluster(nodes=2, cpus=1) as c:
        yield c


# the default (CI) set: a real two-node cluster ---------------------------------------------------
def test_ray_map_is_the_local_map(cluster, temple, local_work, tmp_path):
    nodes = cluster.probe("nodes")["nodes"]
    assert len(nodes) == 2 and sum(n["head"] for n in nodes) == 1
    work = tmp_path / "W"
    r = ok(cluster.pram("map", temple, "--out", work))
    assert "ray at" in r.stdout
    engine = json.loads((work / "map_summary.json").read_text())["engine"]
    assert engine["engine"] == "ray" and engine["nodes"] == 2
    assert len(engine["batches_per_node"]) == 2, engine  # both nodes did work
    assert_same_map(local_work, work)


# bad input and no Ray: no cluster needed -----------------------------------------------------------
def _pram_blocking_ray(*args) -> subprocess.CompletedProcess:
    """`pram ARGS` in a Python where `import ray` fails (as where Ray is not installed)."""
    code = ("import sys; sys.modules['ray'] = None; from pram.cli import main; "
            f"sys.exit(main({[str(a) for a in args]!r}))")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=child_env(), timeout=600)


def _error_line(r: subprocess.CompletedProcess) -> str:
    lines = [ln for ln in r.stderr.replace("\r", "\n").splitlines() if ln.startswith("pram: error:")]
    assert len(lines) == 1, r.stderr
    return lines[0]


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory):
    """A rendered room (no ../shared/data needed) that maps in seconds with SIFT."""
    from pram.demo.scene import generate_scene
    return generate_scene(tmp_path_factory.mktemp("ray") / "scene", seed=3, num_mapping=16, num_queries=3,
                          width=320, height=240)


def test_local_engine_needs_no_ray_and_ray_engine_says_how_to_get_it(small_scene, tmp_path):
    ds = small_scene
    r = _pram_blocking_ray("map", ds, "--out", tmp_path / "W", "--features", "sift")
    assert r.returncode == 0, r.stderr[-3000:]
    r = _pram_blocking_ray("map", ds, "--out", tmp_path / "W2", "--features", "sift", "--engine", "ray")
    assert r.returncode == 1
    assert 'pip install "pram[ray]"' in _error_line(r)
    # the package's own requirements leave Ray to the extra
    import tomllib
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert not [d for d in project["dependencies"] if d.split("[")[0].split(">")[0].strip() == "ray"]
    assert any(d.startswith("ray[train]") for d in project["optional-dependencies"]["ray"])


def test_unreachable_ray_address_is_one_line(small_scene, tmp_path):
    why = ray_unavailable()
    if why:
        pytest.skip(why)
    ds = small_scene
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "pram", "map", str(ds), "--out", str(tmp_path / "W"), "--features",
                        "sift", "--engine", "ray", "--ray-address", "127.0.0.1:9"],  # discard: nobody listens
                       capture_output=True, text=True, env=child_env(), timeout=300)
    assert r.returncode == 1, r.stderr[-3000:]
    assert "no Ray cluster answers at 127.0.0.1:9" in _error_line(r)
    assert time.monotonic() - t0 < 120
    r = subprocess.run([sys.executable, "-m", "pram", "map", str(ds), "--out", str(tmp_path / "W"), "--features",
                        "sift", "--workers", "2"], capture_output=True, text=True, env=child_env(), timeout=300)
    assert r.returncode == 1 and "--workers is for --engine ray" in _error_line(r)
    assert not (tmp_path / "W" / "map.h5").exists()


# long ones (--run-slow) -------------------------------------------------------------------------
class Output:
    """A process's stderr read as it comes (tqdm bars end in \\r): `wait_for(regex)`."""

    def __init__(self, proc: subprocess.Popen):
        import threading
        self.text = ""
        self.proc = proc

        def read():
            for chunk in iter(lambda: proc.stderr.read(256), ""):
                self.text += chunk

        self.thread = threading.Thread(target=read, daemon=True)
        self.thread.start()

    def wait_for(self, pattern: str, timeout: float) -> "re.Match":
        import re
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = None
            for m in re.finditer(pattern, self.text):
                pass
            if m is not None:
                return m
            if self.proc.poll() is not None:
                break
            time.sleep(0.2)
        raise AssertionError(f"no {pattern!r} within {timeout:g} s (exit {self.proc.poll()}):\n{self.text[-3000:]}")


def _driver(cluster: RayCluster, *args) -> tuple[subprocess.Popen, Output]:
    proc = cluster.popen([sys.executable, "-m", "pram", *map(str, args), "--engine", "ray", "--ray-address",
                          cluster.address], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return proc, Output(proc)


@pytest.mark.slow
def test_killed_worker_is_retried_to_the_same_map_and_a_stopped_run_resumes(cluster, temple, local_work, tmp_path):
    # 1. a worker process of the other node is killed while it runs a batch: the batch runs again
    work = tmp_path / "W"
    proc, out = _driver(cluster, "map", temple, "--out", work)
    try:
        victim = cluster.probe("busy-worker", "--timeout", "900", "--min-age", "2", "--driver-pid", str(proc.pid),
                               timeout=960)
        os.kill(victim["pid"], signal.SIGKILL)
        proc.wait(timeout=1800)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, out.text[-5000:]
    attempts = cluster.probe("task-attempts")
    assert attempts["retried"] >= 1, (victim, attempts)
    with pytest.raises(ProcessLookupError):
        os.kill(victim["pid"], 0)
    assert_same_map(local_work, work)
    # 2. the driver is stopped (SIGTERM) once some features are written: the next run resumes them
    work = tmp_path / "W2"
    proc, out = _driver(cluster, "map", temple, "--out", work)
    try:
        out.wait_for(r"features:\s+\d+%\|[^|\r]*\|\s*[2-9]/\d+", timeout=900)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=120) == 143, out.text[-3000:]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert "pram: terminated" in out.text and not (work / "map.h5").exists()
    ok(cluster.pram("map", temple, "--out", work))
    features = json.loads((work / "map_summary.json").read_text())["features"]
    assert features["skipped"] >= 2 and features["extracted"] + features["skipped"] == 10, features
    assert_same_map(local_work, work)


@pytest.fixture(scope="module")
def trained_work(local_work, tmp_path_factory):
    """local_work with a recognizer trained for a few steps on the local engine: read-only."""
    work = tmp_path_factory.mktemp("ray") / "trained"
    shutil.copytree(local_work, work)
    pram_local("train", work, "--max-steps", str(TRAIN_STEPS))
    return work


TRAIN_STEPS = 30


@pytest.mark.slow
def test_ray_batch_localization_gives_the_local_poses(cluster, temple, trained_work, tmp_path):
    queries = temple / "queries_with_intrinsics.txt"
    local, on_ray, shipped = tmp_path / "local.txt", tmp_path / "ray.txt", tmp_path / "shipped.txt"
    pram_local("localize", trained_work, "--queries", queries, "--images", temple / "images", "--out", local)
    r = ok(cluster.pram("localize", trained_work, "--queries", queries, "--images", temple / "images",
                        "--out", on_ray))
    assert "(engine: ray)" in r.stdout
    ok(cluster.run([sys.executable, "-m", "pram", "localize", trained_work, "--queries", queries, "--images",
                    temple / "images", "--out", shipped, "--engine", "ray", "--ray-address", cluster.address,
                    "--ship-images"]))
    a = read_poses(local)
    assert a, "the local engine localized no query"
    for path in (on_ray, shipped):
        b = read_poses(path)
        assert sorted(a) == sorted(b)
        for name in a:
            np.testing.assert_allclose(a[name], b[name], rtol=0, atol=1e-9, err_msg=name)


@pytest.mark.slow
def test_ray_train_runs_ddp_on_two_workers_to_a_usable_recognizer(cluster, temple, local_work, trained_work,
                                                                   tmp_path):
    work = tmp_path / "W"
    shutil.copytree(local_work, work)
    r = cluster.pram("train", work, "--workers", "2", "--max-steps", str(TRAIN_STEPS), timeout=1800)
    if r.returncode != 0 and "Ray Train" in r.stderr and "cannot" in r.stderr:
        pytest.skip(f"Ray Train cannot run here: {r.stderr.strip().splitlines()[-1]}")
    ok(r)
    s = json.loads((work / "training_summary.json").read_text())
    ref = json.loads((trained_work / "training_summary.json").read_text())
    print(f"{TRAIN_STEPS} steps: validation precision local {ref['validation_precision']:.4f}, ray x2 "
          f"{s['validation_precision']:.4f}; final train loss local {ref['final_train_loss']:.4f}, ray x2 "
          f"{s['final_train_loss']:.4f}")
    assert s["engine"] == "ray" and s["workers"] == 2 and s["steps"] == TRAIN_STEPS
    # DDP over two processes computes the gradient of the local run's whole batch: the same training
    assert abs(s["validation_precision"] - ref["validation_precision"]) <= 0.02, (s, ref)
    from pram.mapfile import load_map
    from pram.recognition.model import load_recognizer
    load_recognizer(work / "recognizer.pt", load_map(work / "map.h5").recognizer_key)
    out = tmp_path / "poses.txt"
    pram_local("localize", work, "--queries", temple / "queries_with_intrinsics.txt", "--images",
               temple / "images", "--out", out)
    assert read_poses(out), "the recognizer trained on Ray localized no query"


@pytest.mark.slow
def test_ray_map_with_guided_matching_and_overlap_pairs_is_the_local_map(cluster, temple, tmp_path):
    """The posed-mapping options: the guided matcher (cameras and poses, no model) travels to the workers
    with its stage, and the overlap rule's seed pairs are matched there too."""
    sets = ["--set", "matcher.mapping=guided", "--set", "pairs.rule=overlap"]
    pram_local("map", temple, "--out", tmp_path / "L", *sets)
    ok(cluster.pram("map", temple, "--out", tmp_path / "R", *sets))
    summary = json.loads((tmp_path / "R" / "map_summary.json").read_text())
    assert summary["matching"]["matcher"] == "guided" and summary["engine"]["nodes"] == 2
    assert_same_map(tmp_path / "L", tmp_path / "R")


@pytest.mark.slow
def test_ray_map_across_a_veth_pair_is_the_local_map(temple, local_work, tmp_path):
    """The head and the worker each in a namespace of its own, joined by a veth pair: images (shipped),
    features and matches cross a network interface between the nodes."""
    _skip_without_ray_and_netns()
    with RayCluster(nodes=2, cpus=1, veth=True) as c:
        nodes = c.probe("nodes")["nodes"]
        assert sorted(n["ip"] for n in nodes) == ["10.231.1.1", "10.231.1.2"]
        work = tmp_path / "W"
        ok(c.pram("map", temple, "--out", work, "--ship-images"))
    engine = json.loads((work / "map_summary.json").read_text())["engine"]
    assert engine["nodes"] == 2 and len(engine["batches_per_node"]) == 2 and engine["ship_images"], engine
    assert_same_map(local_work, work)


@pytest.mark.slow
def test_scale_benchmark_runs_on_ray(cluster, tmp_path):
    """benchmarks/scale.py --engine ray on a tiny building, the benchmark a driver in the cluster's namespace."""
    out, js = tmp_path / "runs", tmp_path / "r.json"
    ok(cluster.run([sys.executable, ROOT / "benchmarks" / "scale.py", "--sizes", "40", "--out", out, "--json", js,
                    "--seed", "2", "--max-steps", "3", "--features", "sift", "--queries", "3", "--width", "160",
                    "--height", "120", "--texels-per-metre", "80", "--engine", "ray", "--ray-address",
                    cluster.address, "--workers", "2"], timeout=1800))
    record = json.loads(js.read_text())
    row = record["sizes"][0]
    assert record["engine"] == {"name": "ray", "address": cluster.address, "workers": 2}
    assert row["engine"]["engine"] == "ray" and row["engine"]["nodes"] == 2 and row["train_steps"] == 3
    train = json.loads((out / "40" / "work" / "training_summary.json").read_text())
    assert train["engine"] == "ray" and train["workers"] == 2
    assert "Engine: --engine ray" in js.with_suffix(".md").read_text()
