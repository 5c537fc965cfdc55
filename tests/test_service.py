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
    run_pram([scene], work, cfg, max_minutes=5)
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
    for f in ("map.h5", "recognizer.pt", "datasets.json", "map_summary.json"):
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
    maps = server.client.maps()
    assert len(maps) == 1
    m = maps[0]
    assert m["name"] == "work" and m["scenes"] == ["scene"] and m["landmarks"] >= 2
    assert m["bytes"] == (trained[1] / "map.h5").stat().st_size and m["metric"] is True
    assert m["example_camera"].startswith("PINHOLE 320 240")
    assert server.client.health()["status"] == "ok"
    text = server.client.metrics()
    for series in ("pram_requests_total", "pram_localize_latency_seconds_bucket", "pram_queue_depth"):
        assert series in text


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
