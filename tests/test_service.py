"""`pram serve` / `pram query`: a real uvicorn subprocess on a free loopback port, a real trained WORK."""
from __future__ import annotations

import base64
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

import pram
from pram import PramError
from pram.cli import main
from pram.client import PramClient, ServiceError, encode_multipart

TOKEN = "test-token-0123456789"


# ------------------------------------------------------------------------------------------------
# fixtures: one small trained WORK, servers on it


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A generated scene mapped with SIFT into 4 landmarks, a recognizer trained for 120 steps (about
    a minute) and lambda_i = 20 for its small images: it localizes most mapping images and some
    queries, enough successes and failures to compare."""
    from pram.config import PramConfig
    from pram.demo.scene import generate_scene
    from pram.pipeline import run_pram
    root = tmp_path_factory.mktemp("serve")
    scene = generate_scene(root / "scene", seed=3, num_mapping=24, num_queries=3, width=320, height=240)
    work = root / "work"
    cfg = PramConfig().updated({"features": {"name": "sift"}, "landmarks": {"num_landmarks": 4},
                                "localizer": {"min_inliers": 20}, "train": {"max_steps": 120}})
    run_pram([scene], work, cfg, max_minutes=60)  # a cap only: the 120 steps decide, however busy the machine
    return scene, work


def camera_lines(scene: Path) -> dict[str, str]:
    out = {}
    for ln in (scene / "queries_with_intrinsics.txt").read_text().splitlines():
        if ln.strip():
            name, cam = ln.split(maxsplit=1)
            out[name] = cam
    return out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    def __init__(self, works, *args, token: str | None = None, tmp: Path | None = None):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        cmd = [sys.executable, "-m", "pram", "serve", *map(str, works), "--port", str(self.port), *args]
        if token:
            tf = tmp / f"token-{self.port}"
            tf.write_text(token + "\n")
            cmd += ["--token-file", str(tf)]
        env = dict(os.environ)
        env["PYTHONPATH"] = str(Path(pram.__file__).parents[1]) + os.pathsep + env.get("PYTHONPATH", "")
        self.log = open(tmp / f"server-{self.port}.log", "w+")
        self.proc = subprocess.Popen(cmd, stdout=self.log, stderr=subprocess.STDOUT, env=env)
        self.client = PramClient(self.url, token, timeout=60)
        deadline = time.monotonic() + 120
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"pram serve exited {self.proc.returncode}: {self.output()}")
            try:
                with urllib.request.urlopen(self.url + "/healthz", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"pram serve did not come up: {self.output()}")
            time.sleep(0.2)

    def output(self) -> str:
        self.log.flush()
        self.log.seek(0)
        return self.log.read()[-3000:]

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()


@pytest.fixture(scope="module")
def server(trained, tmp_path_factory):
    """The main server: bearer token, a 1 MB upload limit and a 100,000-pixel limit (320x240 fits)."""
    s = Server([trained[1]], "--max-upload-mb", "1", "--max-pixels", "100000", token=TOKEN,
               tmp=tmp_path_factory.mktemp("srv"))
    yield s
    s.stop()


def copy_work(work: Path, dst: Path) -> Path:
    dst.mkdir(parents=True)
    for f in ("map.h5", "recognizer.pt", "datasets.json", "map_summary.json", "map_stats.json"):
        shutil.copy2(work / f, dst / f)
    return dst


def post(url: str, fields: dict, files: dict | None = None, token: str | None = TOKEN, raw: bytes | None = None,
         content_type: str | None = None):
    """(status, headers, JSON) of a POST, whatever the status."""
    if raw is None:
        raw, content_type = encode_multipart(fields, files or {})
    req = urllib.request.Request(url, data=raw, method="POST")
    req.add_header("Content-Type", content_type)
    if token:
        req.add_header("Authorization", f"Bearer {token}")
    try:
        with urllib.request.urlopen(req, timeout=60) as r:
            return r.status, r.headers, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, e.headers, json.loads(e.read())


# ------------------------------------------------------------------------------------------------
# poses


def test_answered_poses_are_those_of_the_localizer_and_of_pram_localize(trained, server, tmp_path, capsys):
    from pram.geometry import parse_camera
    from pram.io_utils import read_image
    from pram.localization.localizer import Localizer
    scene, work = trained
    cams = camera_lines(scene)
    mapping = (scene / "mapping.txt").read_text().split()[:6]
    names = list(cams) + mapping
    loc = Localizer.from_work(work)
    successes = 0
    for name in names:
        cam = cams.get(name, cams[next(iter(cams))])  # one camera for the whole generated scene
        img = scene / "images" / name
        expected = loc.localize(read_image(img), parse_camera(cam))
        answer = server.client.localize(img, cam)
        assert answer["success"] == expected.success, (name, answer["reason"], expected.reason)
        assert answer["num_inliers"] == expected.num_inliers and answer["num_matches"] == expected.num_matches
        if expected.success:
            successes += 1
            # JSON floats are exact: identical, not close
            assert answer["qvec"] == [float(v) for v in expected.qvec]
            assert answer["tvec"] == [float(v) for v in expected.t]
            assert answer["landmark"] == expected.landmark and answer["scene"] == expected.scene
            R = np.asarray(expected.R)
            assert np.allclose(answer["center"], -R.T @ expected.t)
            assert answer["confidence"] == expected.confidence and 0 < answer["confidence"] <= 1
            for k in ("features", "recognition", "matching", "pose", "total", "decode", "queue", "server"):
                assert answer["timings_ms"][k] >= 0
            assert answer["reason"] is None
        else:
            assert answer["reason"] == expected.reason and answer["confidence"] == 0.0
    assert successes >= 2, "the test WORK localizes too little to compare poses"

    # `pram query` prints the line `pram localize` writes for the same image
    poses = tmp_path / "poses.txt"
    assert main(["localize", str(work), "--queries", str(scene / "queries_with_intrinsics.txt"),
                 "--images", str(scene / "images"), "--out", str(poses)]) == 0
    lines = {ln.split()[0]: ln for ln in poses.read_text().splitlines()}
    assert lines, "pram localize localized no query of the test scene"
    tf = tmp_path / "token"
    tf.write_text(TOKEN)
    capsys.readouterr()
    for name, line in lines.items():
        assert main(["query", server.url, str(scene / "images" / name), "--camera", cams[name],
                     "--token-file", str(tf)]) == 0
        assert capsys.readouterr().out.strip() == line


def test_track_streams_are_those_of_a_local_tracker_and_stay_apart(trained, server, tmp_path, capsys):
    """POST /v1/track: each track id gets its own Tracker; interleaved streams answer exactly what a
    Tracker of their own answers frame by frame; reset starts a track again."""
    from pram.geometry import Pose, parse_camera
    from pram.io_utils import read_image
    from pram.localization.localizer import Localizer
    from pram.localization.tracker import Tracker
    import cv2
    from pram.demo.scene import build_scene, render_view
    from pram.evaluation.metrics import load_gt_poses
    from pram.io_utils import read_json
    scene, work = trained
    cam = next(iter(camera_lines(scene).values()))
    mapping = (scene / "mapping.txt").read_text().split()
    # two short smooth sweeps rendered from the scene, starting at two mapping views
    room, gt, camera = build_scene(int(read_json(scene / "scene.json")["seed"])), load_gt_poses(scene / "gt"), \
        parse_camera(cam)
    streams = {}
    for track_id, start in (("a", mapping[2]), ("b.2", mapping[14])):
        names = []
        for i in range(6):
            turn, _ = cv2.Rodrigues(np.array([0.0, np.radians(0.8 * i), 0.0]))
            R = turn @ gt[start].R
            c = gt[start].center + 0.01 * i * gt[start].R[0]  # 1 cm a frame along the camera's x axis
            pose = Pose(R, -R @ c)
            path = tmp_path / f"{track_id}_{i}.png"
            cv2.imwrite(str(path), cv2.cvtColor(render_view(room, camera, pose).image, cv2.COLOR_RGB2BGR))
            names.append(path)
        streams[track_id] = names
    loc = Localizer.from_work(work)
    local = {k: Tracker(loc) for k in streams}
    modes = []
    for i in range(max(map(len, streams.values()))):
        for track_id, frames in streams.items():  # interleaved, one frame of each in turn
            if i >= len(frames):
                continue
            img = frames[i]
            expected = local[track_id].track(read_image(img), parse_camera(cam))
            answer = server.client.track(track_id, img, cam)
            assert answer["track"] == track_id and answer["frame_index"] == i
            assert answer["mode"] == expected.mode and answer["success"] == expected.success
            assert answer["num_inliers"] == expected.num_inliers
            if expected.success:
                assert answer["qvec"] == [float(v) for v in expected.qvec]
                assert answer["tvec"] == [float(v) for v in np.asarray(expected.t).reshape(3)]
                assert answer["reason"] is None and answer["timings_ms"]["total"] >= 0
            modes.append(answer["mode"])
    assert "tracked" in modes and "relocalized" in modes  # both paths ran through the service

    # reset: the next frame starts the track again (relocalized, never tracked)
    img = streams["a"][-1]
    again = server.client.track("a", img, cam, reset=True)
    assert again["frame_index"] == 0 and again["mode"] in ("relocalized", "lost")
    # the ids are checked
    status, _, body = post(server.url + "/v1/track", {"camera": cam, "track": "no spaces"},
                           {"image": ("x.png", img.read_bytes())})
    assert status == 400 and body["error"] == "bad_track"
    status, _, body = post(server.url + "/v1/track", {"camera": cam}, {"image": ("x.png", img.read_bytes())})
    assert status == 400 and body["error"] == "bad_track"
    # `pram query --track` prints the pose line of a localized frame
    tf = tmp_path / "token"
    tf.write_text(TOKEN)
    capsys.readouterr()
    first = streams["b.2"][0]
    answer = server.client.track("c", first, cam)
    if answer["success"]:
        assert main(["query", server.url, str(first), "--camera", cam, "--token-file", str(tf),
                     "--track", "d"]) == 0
        assert capsys.readouterr().out.split()[0] == first.name


def test_track_registry_is_bounded_and_forgets_idle_and_reloaded_tracks(trained):
    from pram.localization.localizer import Localizer
    from pram.service.maps import ServedMap
    from pram.service.tracks import TrackRegistry
    loc = Localizer.from_work(trained[1])
    served = ServedMap(name="m", localizer=loc, work=trained[1], info={}, generation=1)
    reg = TrackRegistry(max_tracks=2, idle_timeout_s=60)
    a = reg.get(served, "a")
    assert reg.get(served, "a") is a
    reg.get(served, "b")
    reg.get(served, "a")  # a is now the most recently used
    reg.get(served, "c")  # over the bound: b (least recently used) goes
    assert len(reg) == 2 and reg.get(served, "a") is a
    assert reg.get(served, "a", reset=True) is not a
    newer = ServedMap(name="m", localizer=loc, work=trained[1], info={}, generation=2)
    assert reg.get(newer, "c").generation == 2  # a reloaded map starts its tracks again
    idle = TrackRegistry(max_tracks=2, idle_timeout_s=0.0)
    t = idle.get(served, "a")
    time.sleep(0.01)
    assert idle.get(served, "a") is not t


def test_maps_health_and_metrics(trained, server):
    from pram.io_utils import read_json
    from pram.service.workers import default_workers, torch_threads_per_worker
    maps = server.client.maps()
    assert len(maps) == 1
    m = maps[0]
    assert m["name"] == "work" and m["scenes"] == ["scene"] and m["landmarks"] >= 2
    assert m["bytes"] == (trained[1] / "map.h5").stat().st_size and m["metric"] is True
    assert m["example_camera"].startswith("PINHOLE 320 240")
    # every count says which it is, and agrees with the map's own statistics
    stats = read_json(trained[1] / "map_stats.json")
    assert "points" not in m
    assert m["points_kept"] == stats["points3d_kept"] and m["points_stored"] == stats["points3d_stored"]
    assert m["points_reconstructed"] == stats["points3d_reconstructed"]
    assert m["points_kept"] <= m["points_stored"] <= m["points_reconstructed"]
    health = server.client.health()
    assert health["status"] == "ok" and health["workers"] == default_workers()
    # the cores shared out between the workers (one torch thread each on a 2-core machine with 2 workers)
    assert health["torch_threads"] == torch_threads_per_worker(0, health["workers"])
    assert f"{health['workers']} worker(s), {health['torch_threads']} torch thread(s) each" in server.output()
    text = server.client.metrics()
    for series in ("pram_requests_total", "pram_localize_latency_seconds_bucket", "pram_queue_depth"):
        assert series in text


def test_metric_is_the_work_record_not_the_method_strings(trained, tmp_path):
    """`metric` in GET /v1/maps is WorkInfo.metric (datasets.json): a `--scale`d SfM map is metric
    though its method says SfM, a map recorded as not metric is not, whatever its method says."""
    from pram.io_utils import read_json, write_json
    from pram.service.maps import work_metric

    def variant(name: str, metric: bool | None, method: str) -> Path:
        w = copy_work(trained[1], tmp_path / name)
        summary = read_json(w / "map_summary.json")
        for sc in summary["scenes"].values():
            sc["method"] = method
        write_json(w / "map_summary.json", summary)
        if metric is None:
            (w / "datasets.json").unlink()
        else:
            info = read_json(w / "datasets.json")
            info["metric"] = metric
            write_json(w / "datasets.json", info)
        return w
    scaled = variant("scaled", True, "incremental SfM")  # `pram map IMAGES --scale 'A B METRES'`
    unscaled = variant("unscaled", False, "triangulation (known poses)")
    unknown = variant("unknown", None, "triangulation (known poses)")
    assert work_metric(unknown) is None
    s = Server([scaled, unscaled, unknown], "--workers", "1", tmp=tmp_path)
    try:
        got = {m["name"]: m["metric"] for m in s.client.maps()}
    finally:
        s.stop()
    assert got == {"scaled": True, "unscaled": False, "unknown": None}


def test_two_localizations_of_one_map_are_inside_it_at_once(trained):
    """No per-map lock: a real uvicorn with 2 workers on one map, whose recognizer waits at a
    Barrier(2) inside Localizer.localize, answers two simultaneous requests only if both are inside
    the map's localizer at the same time (with a lock the barrier times out and both answer 500)."""
    import uvicorn
    from pram.config import ServeConfig
    from pram.service.app import create_app
    from pram.service.maps import MapRegistry, load_served_map
    from pram.service.server import bind
    scene, work = trained
    served = load_served_map("work", work)
    recognizer = served.localizer.recognizer
    real_predict = recognizer.predict
    barrier = threading.Barrier(2, timeout=30)
    inside: list[str] = []

    def predict(*args, **kwargs):
        inside.append(threading.current_thread().name)
        barrier.wait()  # BrokenBarrierError after 30 s unless the other localization is here too
        return real_predict(*args, **kwargs)
    recognizer.predict = predict
    sock = bind("127.0.0.1", 0)
    url = f"http://127.0.0.1:{sock.getsockname()[1]}"
    maps = MapRegistry([served])
    server = uvicorn.Server(uvicorn.Config(create_app(maps, ServeConfig(workers=2, queue_size=2)),
                                           log_level="warning", lifespan="on"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    try:
        client = PramClient(url, timeout=60)
        deadline = time.monotonic() + 30
        while True:
            try:
                client.health()
                break
            except PramError:
                assert time.monotonic() < deadline, "the in-process server did not come up"
                time.sleep(0.1)
        data = (scene / "images" / "map_000.png").read_bytes()
        results: list = [None, None]

        def one(i: int) -> None:
            results[i] = post(url + "/v1/localize", {"camera": CAM}, {"image": ("q.png", data)}, token=None)
        clients = [threading.Thread(target=one, args=(i,)) for i in range(2)]
        for t in clients:
            t.start()
        for t in clients:
            t.join(90)
        assert all(r is not None for r in results), "a request did not come back in 90 s"
        assert [r[0] for r in results] == [200, 200], \
            f"the two localizations were not inside the map at once: {[r[2] for r in results]}"
        assert len(inside) == 2 and len(set(inside)) == 2  # two workers, inside one Localizer at once
        assert results[0][2]["qvec"] == results[1][2]["qvec"] and results[0][2]["tvec"] == results[1][2]["tvec"]
        # and a reload swaps the map while it serves: the old object finishes, the next request gets the new
        recognizer.predict = real_predict
        new = maps.reload("work")
        assert new is not served and new.generation == 2
        assert client.localize(data, CAM, name="q.png")["map_generation"] == 2
    finally:
        server.should_exit = True
        thread.join(30)
        sock.close()
    assert not thread.is_alive()


def test_frames_of_one_track_run_one_at_a_time_in_the_order_they_came_in():
    """ServedTrack's tickets: frames started in reverse order still run in ticket order; a frame that
    is done without running (refused by the pool, an undecodable image) lets the next one go."""
    from pram.service.tracks import ServedTrack
    track = ServedTrack("t", 1, tracker=None)
    tickets = [track.ticket() for _ in range(5)]
    ran, running, overlap = [], [0], []

    def frame(ticket: int) -> None:
        try:
            if ticket == 2:
                return  # done without its turn
            assert track.wait_turn(ticket, 30)
            running[0] += 1
            overlap.append(running[0])
            time.sleep(0.01)
            ran.append(ticket)
            running[0] -= 1
        finally:
            track.release(ticket)
    threads = [threading.Thread(target=frame, args=(t,)) for t in reversed(tickets)]
    for t in threads:
        t.start()
        time.sleep(0.01)
    for t in threads:
        t.join(30)
    assert ran == [0, 1, 3, 4] and max(overlap) == 1
    later = track.ticket() + 1  # a ticket whose predecessor never finishes waits, bounded
    assert not track.wait_turn(later, 0.05)


# ------------------------------------------------------------------------------------------------
# bad requests: each answered with its status and a one-line message, the service stays up


def _png(w: int, h: int) -> bytes:
    import cv2
    ok, buf = cv2.imencode(".png", np.zeros((h, w, 3), np.uint8))
    return buf.tobytes()


def _image(trained) -> bytes:
    return (trained[0] / "images" / "query_000.png").read_bytes()


CAM = "PINHOLE 320 240 250 250 160 120"
BAD_REQUESTS = {
    # id: (fields, files(trained) -> dict, status, kind, message part)
    "not_an_image": ({"camera": CAM}, lambda t: {"image": ("x.png", b"hello, not an image")}, 400, "bad_image",
                     "not an image"),
    "corrupt_image": ({"camera": CAM}, lambda t: {"image": ("x.png", _image(t)[:60])}, 400, "bad_image", "corrupt"),
    "empty_image": ({"camera": CAM}, lambda t: {"image": ("x.png", b"")}, 400, "bad_image", "empty"),
    "missing_image": ({"camera": CAM}, lambda t: {}, 400, "missing_image", "'image'"),
    "missing_camera": ({}, lambda t: {"image": ("q.png", _image(t))}, 400, "missing_camera", "'camera'"),
    "unknown_camera_model": ({"camera": "FISHEYE 320 240 1 2 3"}, lambda t: {"image": ("q.png", _image(t))}, 400,
                             "bad_camera", "unsupported camera model"),
    "wrong_parameter_count": ({"camera": "PINHOLE 320 240 250 250"}, lambda t: {"image": ("q.png", _image(t))},
                              400, "bad_camera", "needs 4 parameters"),
    "non_numeric_camera": ({"camera": "PINHOLE 320 240 f 250 160 120"}, lambda t: {"image": ("q.png", _image(t))},
                           400, "bad_camera", "non-numeric"),
    "camera_size_mismatch": ({"camera": "PINHOLE 640 480 500 500 320 240"},
                             lambda t: {"image": ("q.png", _image(t))}, 400, "camera_mismatch", "640x480"),
    "unknown_map": ({"camera": CAM, "map": "nope"}, lambda t: {"image": ("q.png", _image(t))}, 404, "unknown_map",
                    "unknown map 'nope'"),
    "upload_too_large": ({"camera": CAM}, lambda t: {"image": ("big.png", b"\0" * (1024 * 1024 + 10))}, 413,
                         "upload_too_large", "bytes"),
    "too_many_pixels": ({"camera": "PINHOLE 400 300 250 250 200 150"}, lambda t: {"image": ("b.png", _png(400, 300))},
                        413, "too_many_pixels", "120,000 pixels"),
}


@pytest.mark.parametrize("case", list(BAD_REQUESTS))
def test_bad_request_is_answered_with_status_and_message(trained, server, case):
    fields, files, status, kind, part = BAD_REQUESTS[case]
    code, _, body = post(server.url + "/v1/localize", fields, files(trained))
    assert (code, body["error"]) == (status, kind), body
    assert part in body["detail"] and "\n" not in body["detail"]
    assert server.client.health()["status"] == "ok"
    assert f'pram_errors_total{{kind="{kind}"}}' in server.client.metrics()


def test_not_multipart_is_a_bad_request(server):
    code, _, body = post(server.url + "/v1/localize", {}, raw=b'{"camera": 1}', content_type="application/json")
    assert code == 400 and body["error"] == "bad_form" and "multipart/form-data" in body["detail"]


# ------------------------------------------------------------------------------------------------
# auth


def test_bearer_token_is_required(trained, server):
    files = {"image": ("q.png", _image(trained))}
    for token, detail in ((None, "Authorization: Bearer"), ("wrong-token-000000", "wrong bearer token")):
        code, headers, body = post(server.url + "/v1/localize", {"camera": CAM}, files, token=token)
        assert code == 401 and body["error"] == "unauthorized" and detail in body["detail"]
        assert headers["WWW-Authenticate"] == "Bearer"
    with pytest.raises(ServiceError) as e:
        PramClient(server.url).maps()
    assert e.value.status == 401
    with pytest.raises(ServiceError):
        PramClient(server.url, "x" * len(TOKEN)).metrics()
    code, _, body = post(server.url + "/v1/localize", {"camera": CAM}, files)
    assert code == 200 and "success" in body
    # health stays open for probes
    assert PramClient(server.url).health()["status"] == "ok"


# ------------------------------------------------------------------------------------------------
# pressure, reload, shutdown


def test_worker_pool_refuses_past_its_capacity():
    import asyncio
    from pram.service.workers import Overloaded, ShuttingDown, WorkerPool
    gate = threading.Event()
    pool = WorkerPool(1, 1)

    async def run():
        a = pool.submit(gate.wait, 10)
        b = pool.submit(lambda: 7)
        with pytest.raises(Overloaded):
            pool.submit(lambda: 8)
        assert pool.retry_after_s() >= 1
        gate.set()
        (ra, _), (rb, _) = await a, await b
        assert (ra, rb) == (True, 7)
        c = pool.submit(lambda: 9)  # capacity back after the burst
        assert (await c)[0] == 9
        pool.close(5)
        with pytest.raises(ShuttingDown):
            pool.submit(lambda: 0)
    asyncio.run(run())


def test_overload_sheds_with_503_and_recovers(trained, tmp_path):
    s = Server([trained[1]], "--workers", "1", "--queue", "1", tmp=tmp_path)
    try:
        data = _image(trained)
        barrier = threading.Barrier(16)
        results = []

        def one():
            barrier.wait()
            results.append(post(s.url + "/v1/localize", {"camera": CAM}, {"image": ("q.png", data)}, token=None))
        threads = [threading.Thread(target=one) for _ in range(16)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        codes = [r[0] for r in results]
        assert len(codes) == 16 and set(codes) <= {200, 503}, codes
        shed = [r for r in results if r[0] == 503]
        assert shed, "16 simultaneous requests on 1 worker + 1 queue slot shed nothing"
        assert codes.count(200) >= 2
        for _, headers, body in shed:
            assert body["error"] == "overloaded" and int(headers["Retry-After"]) >= 1
        # recovers without a restart
        assert s.client.localize(trained[0] / "images" / "query_000.png", CAM)["map"] == "work"
        assert f'pram_errors_total{{kind="overloaded"}} {float(len(shed))}' in s.client.metrics()
        assert s.proc.poll() is None
    finally:
        s.stop()


def test_reload_swaps_atomically_and_refuses_a_corrupt_map(trained, tmp_path):
    scene, work = trained
    served = copy_work(work, tmp_path / "kitchen")
    s = Server([served, work], "--workers", "1", tmp=tmp_path)  # two maps: "kitchen" (the default), "work"
    img = scene / "images" / "map_000.png"
    try:
        assert [m["name"] for m in s.client.maps()] == ["kitchen", "work"]
        before = s.client.localize(img, CAM)
        assert before["map"] == "kitchen" and before["map_generation"] == 1
        other = s.client.localize(img, CAM, map="work")
        assert other["map"] == "work" and other["qvec"] == before["qvec"]
        # requests during a reload see the old or the new map, whole: same pose either way
        answers, stop = [], threading.Event()

        def hammer():
            while not stop.is_set() and len(answers) < 20:
                answers.append(s.client.localize(img, CAM))
        t = threading.Thread(target=hammer)
        t.start()
        try:
            r = s.client.reload("kitchen")
        finally:
            stop.set()
            t.join(60)
        assert r["map"]["generation"] == 2
        assert answers and all(a["qvec"] == before["qvec"] and a["tvec"] == before["tvec"] for a in answers)
        assert s.client.localize(img, CAM)["map_generation"] == 2

        good = (served / "map.h5").read_bytes()
        (served / "map.h5").write_bytes(good[: len(good) // 3])  # a half-written map
        with pytest.raises(ServiceError) as e:
            s.client.reload("kitchen")
        assert e.value.status == 422 and e.value.kind == "reload_refused" and "keeps serving" in e.value.detail
        after = s.client.localize(img, CAM)
        assert after["map_generation"] == 2 and after["qvec"] == before["qvec"]
        assert s.client.localize(img, CAM, map="work")["map_generation"] == 1  # the other map untouched
        with pytest.raises(ServiceError) as e:
            s.client.reload("nope")
        assert e.value.status == 404

        # SIGHUP reloads every map once the files are good again
        (served / "map.h5").write_bytes(good)
        s.proc.send_signal(signal.SIGHUP)
        deadline = time.monotonic() + 60
        while [m["generation"] for m in s.client.maps()] != [3, 2]:
            assert time.monotonic() < deadline, "SIGHUP did not reload the map"
            time.sleep(0.2)
        assert s.client.localize(img, CAM)["qvec"] == before["qvec"]
        assert 'pram_map_reloads_total{map="kitchen",result="refused"} 1.0' in s.client.metrics()
    finally:
        s.stop()


def test_sigterm_lets_in_flight_requests_finish_and_refuses_new_ones(trained, tmp_path):
    s = Server([trained[1]], "--workers", "1", tmp=tmp_path)
    img = trained[0] / "images" / "map_001.png"
    results = []

    def one():
        try:
            results.append(s.client.localize(img, CAM))
        except Exception as e:  # noqa: BLE001 - recorded for the assertion
            results.append(e)
    try:
        s.client.localize(img, CAM)  # warm
        threads = [threading.Thread(target=one) for _ in range(3)]
        for t in threads:
            t.start()
        deadline = time.monotonic() + 10
        while "pram_busy_workers 1.0" not in s.client.metrics():
            assert time.monotonic() < deadline
            time.sleep(0.02)
        s.proc.send_signal(signal.SIGTERM)
        # new connections are refused while the accepted requests are still being answered
        deadline = time.monotonic() + 5
        while True:
            try:
                socket.create_connection(("127.0.0.1", s.port), timeout=1).close()
            except ConnectionRefusedError:
                break
            assert time.monotonic() < deadline, "still accepting connections 5 s after SIGTERM"
            time.sleep(0.01)
        assert len(results) < 3, "the in-flight requests were answered before the listener closed"
        for t in threads:
            t.join(60)
        assert len(results) == 3 and all(isinstance(r, dict) and "success" in r for r in results), results
        s.proc.wait(60)
        with pytest.raises(PramError, match="cannot reach"):
            s.client.health()
        assert s.proc.returncode in (0, 143, -signal.SIGTERM)  # 143: pram's documented SIGTERM exit
        assert "Traceback" not in s.output()
    finally:
        s.stop()


# ------------------------------------------------------------------------------------------------
# command line


def test_serve_and_query_refuse_bad_input_in_one_line(tmp_path, capsys):
    assert main(["serve", str(tmp_path / "missing")]) == 1
    assert "map.h5" in capsys.readouterr().err
    (tmp_path / "t").write_text("short\n")
    assert main(["serve", str(tmp_path), "--token-file", str(tmp_path / "t")]) == 1
    assert "at least 8 characters" in capsys.readouterr().err
    img = tmp_path / "q.png"
    img.write_bytes(_png(8, 8))
    assert main(["query", f"http://127.0.0.1:{free_port()}", str(img), "--camera", "PINHOLE 8 8 5 5 4 4"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("pram: error: cannot reach") and err.count("\n") == 1


def test_loopback_detection():
    from pram.service.server import bind, exposure_warning, is_loopback
    assert is_loopback("127.0.0.1") and is_loopback("localhost") and is_loopback("::1")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.4")
    assert exposure_warning("127.0.0.1", 8000, False) is None
    assert "reachable from other machines" in exposure_warning("0.0.0.0", 8000, True)
    assert "without --token-file" in exposure_warning("0.0.0.0", 8000, False)
    assert "without --token-file" not in exposure_warning("0.0.0.0", 8000, True)
    sock = bind("127.0.0.1", 0)
    try:
        with pytest.raises(PramError, match="cannot listen"):
            bind("127.0.0.1", sock.getsockname()[1])
    finally:
        sock.close()


# ------------------------------------------------------------------------------------------------
# the page, in a real browser


@pytest.mark.browser
def test_page_localizes_a_dropped_image_and_draws_it_in_the_3d_view(trained, server, tmp_path):
    from urllib.parse import urlencode
    from test_demo import CHROMIUM_FLAGS, _chromium
    exe = _chromium()
    scene, _ = trained
    import cv2
    # a JPEG: the page gets the image as a data: URL on the command line (at most 128 kB an argument)
    for name in (scene / "mapping.txt").read_text().split()[:8]:
        data = cv2.imencode(".jpg", cv2.imread(str(scene / "images" / name)), [cv2.IMWRITE_JPEG_QUALITY, 92])[1]
        data = data.tobytes()
        expected = server.client.localize(data, CAM, name=name)
        if expected["success"]:
            break
    assert expected["success"], "the test WORK localizes none of its first mapping images"
    url = server.url + "/?" + urlencode({"token": TOKEN, "camera": CAM, "name": name,
                                         "image": "data:image/jpeg;base64," + base64.b64encode(data).decode()})
    flags = CHROMIUM_FLAGS + [f"--user-data-dir={tmp_path / 'profile'}", "--enable-logging=stderr", "--v=0"]
    dom = subprocess.run([exe, *flags, "--dump-dom", url], capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0
    assert "Uncaught" not in dom.stderr, dom.stderr[-2000:]
    assert 'data-state="localized"' in dom.stdout, dom.stdout[-3000:]
    line = " ".join([name] + [f"{v:.6f}" for v in expected["qvec"] + expected["tvec"]])
    assert line in dom.stdout
    # plotly drew the map's WebGL scene and the query camera's trace is in its legend
    assert "gl-container" in dom.stdout and "query camera" in dom.stdout
    # and the camera is drawn: magenta (#ff00ff, a colour no landmark has) inside the 3D view
    shot = tmp_path / "shot.png"
    r = subprocess.run([exe, *CHROMIUM_FLAGS, f"--user-data-dir={tmp_path / 'profile2'}", "--window-size=1200,1400",
                        f"--screenshot={shot}", url], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and shot.is_file()
    img = cv2.imread(str(shot)).astype(int)
    magenta = (img[..., 2] > 200) & (img[..., 0] > 200) & (img[..., 1] < 60)
    assert magenta.sum() > 20, "the query camera is not drawn in the 3D view"


class DevToolsPipe:
    """Headless chromium driven over the DevTools protocol on a pipe (`--remote-debugging-pipe`: the
    browser reads JSON commands on its fd 3 and writes answers and events on its fd 4, each message
    ending in a NUL byte). Every wait is bounded."""

    def __init__(self, exe: str, flags: list[str], log: Path, timeout: float = 30.0):
        self.timeout = timeout
        cmd_r, self._cmd_w = os.pipe()
        self._out_r, out_w = os.pipe()

        def child_fds():  # the browser's fd 3 and 4 are the pipes' ends
            os.dup2(cmd_r, 3)
            os.dup2(out_w, 4)
        self._log = open(log, "w")
        self.proc = subprocess.Popen([exe, *flags, "--remote-debugging-pipe", "about:blank"], stdin=subprocess.DEVNULL,
                                     stdout=self._log, stderr=subprocess.STDOUT, preexec_fn=child_fds, pass_fds=(3, 4))
        os.close(cmd_r)
        os.close(out_w)
        self._answers: dict[int, dict] = {}
        self.events: list[dict] = []
        self._cond = threading.Condition()
        self._next_id = 0
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        buf = b""
        while True:
            try:
                chunk = os.read(self._out_r, 1 << 16)
            except OSError:
                chunk = b""
            if not chunk:
                break
            buf += chunk
            *messages, buf = buf.split(b"\0")
            with self._cond:
                for raw in messages:
                    msg = json.loads(raw)
                    if "id" in msg:
                        self._answers[msg["id"]] = msg
                    else:
                        self.events.append(msg)
                self._cond.notify_all()
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    _closed = False

    def send(self, method: str, params: dict | None = None, session: str | None = None,
             timeout: float | None = None) -> dict:
        with self._cond:
            self._next_id += 1
            mid = self._next_id
        msg = {"id": mid, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self._cmd_w, json.dumps(msg).encode() + b"\0")
        with self._cond:
            ok = self._cond.wait_for(lambda: mid in self._answers or self._closed, timeout or self.timeout)
            answer = self._answers.pop(mid, None)
        assert ok and answer is not None, f"no answer to {method} in {timeout or self.timeout:.0f} s"
        assert "error" not in answer, f"{method}: {answer['error']}"
        return answer.get("result", {})

    def open(self, url: str) -> str:
        """A page session on `url` (its load not awaited)."""
        pages = [t for t in self.send("Target.getTargets")["targetInfos"] if t["type"] == "page"]
        target = pages[0]["targetId"] if pages else self.send("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = self.send("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        for domain in ("Runtime", "Page"):
            self.send(f"{domain}.enable", session=session)
        self.send("Page.navigate", {"url": url}, session)
        return session

    def evaluate(self, session: str, expression: str):
        r = self.send("Runtime.evaluate", {"expression": expression, "returnByValue": True}, session)
        assert "exceptionDetails" not in r, r["exceptionDetails"]
        return r["result"].get("value")

    def wait_for(self, session: str, expression: str, timeout: float, what: str):
        deadline = time.monotonic() + timeout
        while True:
            value = self.evaluate(session, expression)
            if value:
                return value
            assert time.monotonic() < deadline, f"{what}: not within {timeout:.0f} s"
            time.sleep(0.1)

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.send("Browser.close", timeout=10)
            except AssertionError:
                pass
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        os.close(self._cmd_w)
        self._reader.join(10)
        os.close(self._out_r)
        self._log.close()


@pytest.mark.browser
def test_page_shows_the_pose_of_an_image_chosen_in_its_file_input(trained, server, tmp_path):
    """A real `pram serve`, a real headless chromium over the DevTools protocol: the page at `/` lists
    the map, an image is chosen in its file input, and the page shows the pose and the landmark the
    service answers for that image."""
    from urllib.parse import urlencode
    from test_demo import CHROMIUM_FLAGS, _chromium
    import cv2
    exe = _chromium()
    scene, _ = trained
    for name in (scene / "mapping.txt").read_text().split()[:8]:
        image = scene / "images" / name
        expected = server.client.localize(image, CAM)
        if expected["success"]:
            break
    assert expected["success"], "the test WORK localizes none of its first mapping images"
    m = server.client.maps()[0]
    flags = [f for f in CHROMIUM_FLAGS if not f.startswith("--virtual-time-budget")]
    flags += [f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1200,1400"]
    browser = DevToolsPipe(exe, flags, tmp_path / "chromium.log")
    try:
        page = browser.open(server.url + "/?" + urlencode({"token": TOKEN, "camera": CAM}))
        # the maps are listed and the 3D view drawn before the page asks for an image
        browser.wait_for(page, "location.origin === %s && document.getElementById('status')?.textContent"
                               "?.startsWith('drop an image')" % json.dumps(server.url), 60,
                         "the page did not list the maps")
        info = browser.evaluate(page, "document.getElementById('mapinfo').textContent")
        assert f"{m['points_kept']:,} points kept for landmark matching" in info, info
        assert f"{m['points_stored']:,} stored for refinement" in info, info
        doc = browser.send("DOM.getDocument", {"depth": 0}, page)
        node = browser.send("DOM.querySelector", {"nodeId": doc["root"]["nodeId"], "selector": "#file"}, page)
        browser.send("DOM.setFileInputFiles", {"files": [str(image)], "nodeId": node["nodeId"]}, page)
        state = browser.wait_for(page, "['localized', 'failed', 'error'].includes(document.body.dataset.state) && "
                                       "document.body.dataset.state", 60, "the page showed no answer")
        shown = browser.evaluate(page, "({pose: document.getElementById('pose').textContent, "
                                       "status: document.getElementById('status').textContent, "
                                       "answer: JSON.parse(document.getElementById('answer').textContent)})")
        assert state == "localized", shown["status"]
        line = " ".join([name] + [f"{v:.6f}" for v in expected["qvec"] + expected["tvec"]])
        assert shown["pose"] == line
        assert f"localized on landmark {expected['landmark']} with {expected['num_inliers']} inliers" in shown["status"]
        assert shown["answer"]["qvec"] == expected["qvec"] and shown["answer"]["landmark"] == expected["landmark"]
        # the query camera is drawn in the 3D view: magenta (#ff00ff, a colour no landmark has)
        shot = base64.b64decode(browser.send("Page.captureScreenshot", {"format": "png"}, page)["data"])
        (tmp_path / "page.png").write_bytes(shot)  # to look at when this fails
        img = cv2.imdecode(np.frombuffer(shot, np.uint8), cv2.IMREAD_COLOR).astype(int)
        magenta = (img[..., 2] > 200) & (img[..., 0] > 200) & (img[..., 1] < 60)
        assert magenta.sum() > 20, "the query camera is not drawn in the 3D view"
        thrown = [e for e in browser.events if e.get("method") == "Runtime.exceptionThrown"]
        assert not thrown, thrown[0]["params"]["exceptionDetails"]
    finally:
        browser.close()


def test_load_benchmark_writes_its_phases_as_json(trained, tmp_path):
    """benchmarks/load.py on the tiny WORK, a few requests a phase: --json holds every phase of its
    table with the fields the issue asks for."""
    scene, work = trained
    out = tmp_path / "load.json"
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "load.py"
    env = dict(os.environ)
    env["PYTHONPATH"] = str(Path(pram.__file__).parents[1]) + os.pathsep + env.get("PYTHONPATH", "")
    r = subprocess.run([sys.executable, str(script), str(work), str(scene), "--clients", "1", "2", "--workers", "2",
                        "--duration", "5", "--max-requests", "3", "--overload", "2", "--overload-duration", "1",
                        "--recovery-requests", "2", "--paired", "1", "--queries", "2", "--log", str(tmp_path / "srv.log"),
                        "--json", str(out)], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    d = json.loads(out.read_text())
    phases = d["phases"]
    assert [(p["name"], p["clients"]) for p in phases] == [("sustained", 1), ("sustained", 2), ("overload", None),
                                                           ("recovery", 1)]
    for p in phases:
        for k in ("throughput_rps", "p50_ms", "p95_ms", "p99_ms", "errors", "mismatches"):
            assert k in p, k
        assert p["mismatches"] == 0 and p["requests"] <= 3
    for p in phases[:2] + phases[3:]:
        assert p["errors"] == 0 and p["answered"] == p["requests"] > 0
        assert 0 < p["p50_ms"] <= p["p95_ms"] <= p["p99_ms"] and p["throughput_rps"] > 0
    assert d["throughput_ratio_2_to_1"] == pytest.approx(phases[1]["throughput_rps"] / phases[0]["throughput_rps"])
    assert d["server"]["workers"] == 2 and d["server"]["torch_threads"] >= 1
    assert "throughput 2 clients / 1 client:" in r.stdout and "| overload |" in r.stdout
