"""Benchmark converters: small fixtures in each official layout, converted and checked geometrically.

Each test writes the source conventions by hand (camera->world matrices, camera centre + quaternion,
NVM centre + rotation + measurement distortion) and compares where a known 3D point lands in the
image computed that way with where the converted dataset (layout.Camera via pycolmap, layout.Pose)
puts it.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from pram import PramError
from pram.datasets.converters import aachen, cambridge, nvm
from pram.datasets.layout import expand_dataset_args, load_dataset, load_datasets, write_colmap_text_model
from pram.datasets.prepare import detect_preset, prepare_dataset, write_submission
from pram.geometry import Camera, Pose, rotmat_to_qvec

RNG = np.random.default_rng(0)


def random_rotation(rng=RNG) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def write_image(path: Path, w: int, h: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.zeros((h, w, 3), np.uint8)
    img[: h // 2] = 80
    assert cv2.imwrite(str(path), img)


def project_converted(ds, name: str, X: np.ndarray) -> np.ndarray:
    cam = ds.cameras[name].to_pycolmap()
    pose = ds.poses[name]
    return np.asarray(cam.img_from_cam((pose.R @ X + pose.t)[None]))[0]


def point_in_front(T_cw: np.ndarray, rng=RNG) -> np.ndarray:
    """A world point 2-4 m in front of a camera given by its camera->world matrix."""
    p_cam = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.4, 0.4), rng.uniform(2, 4), 1.0])
    return (T_cw @ p_cam)[:3]


def project_pinhole_cw(T_cw: np.ndarray, K: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Source convention of 7/12-Scenes: invert the camera->world matrix (by a general inverse)."""
    x = (np.linalg.inv(T_cw) @ np.append(X, 1.0))[:3]
    uv = K @ x
    return uv[:2] / uv[2]


# ---------------------------------------------------------------------------------------------
# 7-Scenes


def make_7scenes(root: Path, scene: str, train=(1,), test=(2,), frames=3) -> dict[str, np.ndarray]:
    d = root / scene
    d.mkdir(parents=True)
    (d / "TrainSplit.txt").write_text("".join(f"sequence{s}\n" for s in train))
    (d / "TestSplit.txt").write_text("".join(f"sequence{s}\r\n" for s in test))  # CRLF as some copies have
    mats = {}
    for s in list(train) + list(test):
        for i in range(frames):
            T = np.eye(4)
            T[:3, :3] = random_rotation()
            T[:3, 3] = RNG.uniform(-2, 2, 3)
            name = f"seq-{s:02d}/frame-{i:06d}"
            write_image(d / f"{name}.color.png", 640, 480)
            np.savetxt(d / f"{name}.pose.txt", T, fmt="%.9e")
            mats[f"{name}.color.png"] = T
    return mats


def test_7scenes_poses_intrinsics_split(tmp_path):
    src = tmp_path / "7scenes"
    mats = {"chess": make_7scenes(src, "chess"), "fire": make_7scenes(src, "fire", train=(1, 3), test=(2,), frames=2)}
    out = tmp_path / "out"
    done = prepare_dataset("7scenes", src, out)
    assert [p.name for p in done] == ["chess", "fire"]
    K = np.array([[525.0, 0, 320], [0, 525, 240], [0, 0, 1]])
    for scene, m in mats.items():
        ds = load_dataset(out / scene)
        assert sorted(ds.mapping + ds.queries) == sorted(m)
        assert all(n.startswith("seq-02/") for n in ds.queries)
        assert not any(n.startswith("seq-02/") for n in ds.mapping)
        for n, T in m.items():
            assert ds.cameras[n].model == "PINHOLE" and (ds.cameras[n].width, ds.cameras[n].height) == (640, 480)
            X = point_in_front(T)
            np.testing.assert_allclose(project_converted(ds, n, X), project_pinhole_cw(T, K, X), atol=1e-6)
            assert (ds.image_path(n)).is_symlink()
            assert ds.image_path(n).resolve() == (src / scene / n).resolve()
    # the group is one multi-scene map, tagged with its preset
    assert expand_dataset_args([out]) == [out / "chess", out / "fire"]
    assert detect_preset(out) == "7scenes" and detect_preset(out / "fire") == "7scenes"
    assert json.loads((out / "chess" / "pram.json").read_text())["source"] == str((src / "chess").resolve())
    assert [d.prefix for d in load_datasets([out])] == ["chess/", "fire/"]


def test_7scenes_copy_scene_filter_and_rerun(tmp_path):
    src = tmp_path / "7scenes"
    make_7scenes(src, "heads")
    make_7scenes(src, "stairs")
    out = tmp_path / "out"
    done = prepare_dataset("7scenes", src, out, scenes=["heads"], link_images=False)
    assert done == [out / "heads"] and not (out / "stairs").exists()
    img = out / "heads" / "images" / "seq-01" / "frame-000000.color.png"
    assert img.is_file() and not img.is_symlink()
    prepare_dataset("7scenes", src, out, scenes=["heads"])  # a prepared dataset may be replaced
    assert img.is_symlink()
    with pytest.raises(PramError, match="not found"):
        prepare_dataset("7scenes", src, out, scenes=["kitchen"])


def test_7scenes_errors(tmp_path):
    src = tmp_path / "7scenes"
    make_7scenes(src, "chess")
    (src / "chess" / "TestSplit.txt").unlink()
    with pytest.raises(PramError, match="TestSplit.txt"):
        prepare_dataset("7scenes", src, tmp_path / "out")
    (src / "chess" / "TestSplit.txt").write_text("sequence9\n")
    (src / "chess" / "seq-09.zip").write_bytes(b"PK")
    with pytest.raises(PramError, match="zipped"):
        prepare_dataset("7scenes", src, tmp_path / "out")
    (src / "chess" / "TestSplit.txt").write_text("the second one\n")
    with pytest.raises(PramError, match="sequence1"):
        prepare_dataset("7scenes", src, tmp_path / "out")
    # an existing folder that is not a prepared dataset is never overwritten
    (src / "chess" / "TestSplit.txt").write_text("sequence2\n")
    keep = tmp_path / "mine" / "chess"
    keep.mkdir(parents=True)
    (keep / "notes.txt").write_text("precious")
    with pytest.raises(PramError, match="refusing"):
        prepare_dataset("7scenes", src, tmp_path / "mine")
    assert (keep / "notes.txt").read_text() == "precious"
    with pytest.raises(PramError, match="unknown benchmark"):
        prepare_dataset("7-scenes", src, tmp_path / "out")


# ---------------------------------------------------------------------------------------------
# 12-Scenes

INFO_12 = """m_versionNumber = 4
m_sensorName = StructureSensor
m_colorWidth = 128
m_colorHeight = 96
m_depthWidth = 64
m_depthHeight = 48
m_depthShift = 1000
m_calibrationColorIntrinsic = 115.83 0 64.9 0 0 115.35 48.35 0 0 0 1 0 0 0 0 1
m_calibrationColorExtrinsic = 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1
m_calibrationDepthIntrinsic = 57.2 0 32 0 0 57.2 24 0 0 0 1 0 0 0 0 1
m_calibrationDepthExtrinsic = 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1
m_frames.size = 7
"""


def make_12scenes(scene: Path, split: str, invalid=(4,), n=7) -> dict[str, np.ndarray]:
    data = scene / "data"
    data.mkdir(parents=True)
    (scene / "info.txt").write_text(INFO_12)
    (scene / "split.txt").write_text(split)
    mats = {}
    for i in range(n):
        T = np.eye(4)
        T[:3, :3] = random_rotation()
        T[:3, 3] = RNG.uniform(-3, 3, 3)
        write_image(data / f"frame-{i:06d}.color.jpg", 128, 96)
        if i in invalid:
            (data / f"frame-{i:06d}.pose.txt").write_text("-inf -inf -inf -inf\n" * 4)
        else:
            np.savetxt(data / f"frame-{i:06d}.pose.txt", T)
            mats[f"frame-{i:06d}.color.jpg"] = T
    return mats


def test_12scenes_split_invalid_poses_intrinsics(tmp_path):
    src = tmp_path / "12scenes"
    m1 = make_12scenes(src / "apt1" / "kitchen", "sequence0 [frames=3]  [start=0 ; end=2]\n"
                                                 "sequence1 [frames=4]  [start=3 ; end=6]\n")
    m2 = make_12scenes(src / "office2" / "5a", "sequence0 [frames=2]\nsequence1 [frames=5]\n", invalid=(0,))
    out = tmp_path / "out"
    done = prepare_dataset("12scenes", src, out)
    assert [p.name for p in done] == ["apt1-kitchen", "office2-5a"]
    K = np.array([[115.83, 0, 64.9], [0, 115.35, 48.35], [0, 0, 1]])
    ds = load_dataset(out / "apt1-kitchen")
    assert ds.queries == [f"frame-{i:06d}.color.jpg" for i in (0, 1, 2)]
    assert ds.mapping == [f"frame-{i:06d}.color.jpg" for i in (3, 5, 6)]  # frame 4: -inf pose
    ds2 = load_dataset(out / "office2-5a")
    assert ds2.queries == ["frame-000001.color.jpg"] and len(ds2.mapping) == 5
    for d, m in ((ds, m1), (ds2, m2)):
        for n, T in m.items():
            X = point_in_front(T)
            np.testing.assert_allclose(project_converted(d, n, X), project_pinhole_cw(T, K, X), atol=1e-6)
    assert detect_preset(out) == "12scenes"
    assert json.loads((out / "apt1-kitchen" / "pram.json").read_text())["skipped_invalid_poses"] == 1
    assert prepare_dataset("12scenes", src / "apt1" / "kitchen", tmp_path / "one") == [tmp_path / "one" / "apt1-kitchen"]


def test_12scenes_errors(tmp_path):
    scene = tmp_path / "apt2" / "bed"
    make_12scenes(scene, "sequence0 [frames=3]\n")
    (scene / "split.txt").unlink()
    with pytest.raises(PramError, match="split.txt"):
        prepare_dataset("12scenes", tmp_path, tmp_path / "out")
    (scene / "split.txt").write_text("whatever\n")
    with pytest.raises(PramError, match=r"frames=N"):
        prepare_dataset("12scenes", tmp_path, tmp_path / "out")
    (scene / "split.txt").write_text("sequence0 [frames=3]\n")
    (scene / "info.txt").write_text(INFO_12.replace("m_colorWidth = 128", "m_colorWidth = 1296"))
    with pytest.raises(PramError, match="info.txt says"):
        prepare_dataset("12scenes", tmp_path, tmp_path / "out")


# ---------------------------------------------------------------------------------------------
# NVM distortion and Cambridge Landmarks


def distort_by_cubic(xu: np.ndarray, k: float) -> np.ndarray:
    """Independent inverse of the NVM undistortion x_u = x_d (1 + k r_d^2): the real root of the cubic
    k r^3 + r - r_u = 0 nearest r_u."""
    ru = np.linalg.norm(xu)
    if ru == 0 or k == 0:
        return xu.copy()
    roots = np.roots([k, 0.0, 1.0, -ru])
    real = roots[np.abs(roots.imag) < 1e-9].real
    rd = real[np.argmin(np.abs(real - ru))]
    return xu * rd / ru


@pytest.mark.parametrize("k", [-0.08, -0.02, 0.0, 0.03, 0.12])
def test_nvm_distortion_convention(k):
    f, w, h = 1670.0, 1920, 1080
    cam, err = nvm.colmap_camera_from_nvm(f, k, w, h)
    assert err < (0.1 if abs(k) < 0.1 else 0.2)  # strong distortion: RADIAL cannot follow NVM's model exactly
    pc = cam.to_pycolmap()
    for m in ([950.0, 530.0], [-700.0, 300.0], [10.0, -500.0], [0.0, 0.0]):
        m = np.array(m)
        xu = nvm.nvm_undistort((m / f)[None], k)[0]  # the NVM model, pixel measurement -> undistorted ray
        np.testing.assert_allclose(distort_by_cubic(xu, k), m / f, atol=1e-12)
        np.testing.assert_allclose(nvm.nvm_distort(xu[None], k)[0], m / f, atol=1e-10)
        uv = np.asarray(pc.img_from_cam(np.array([[xu[0], xu[1], 1.0]])))[0]
        np.testing.assert_allclose(uv, m + [w / 2, h / 2], atol=max(err, 1e-9) + 1e-9)
    if k:
        # COLMAP's coefficient has the opposite sign; taking the NVM value as is lands pixels away
        assert np.sign(cam.params[3]) == -np.sign(k)
        wrong = Camera("SIMPLE_RADIAL", w, h, np.array([f, w / 2, h / 2, k])).to_pycolmap()
        xu = nvm.nvm_undistort(np.array([[950.0, 530.0]]) / f, k)[0]
        uv = np.asarray(wrong.img_from_cam(np.array([[xu[0], xu[1], 1.0]])))[0]
        assert np.linalg.norm(uv - [950 + w / 2, 530 + h / 2]) > 5


def qvec_line(R: np.ndarray) -> str:
    return " ".join(f"{v:.12f}" for v in rotmat_to_qvec(R))


def make_cambridge(scene: Path, n_train=3, n_test=2, img_size=(1024, 576), nvm_ext=".jpg"):
    """Images at `img_size`, the NVM computed on 1920x1080 frames with per-camera f and k."""
    cams = []
    for i in range(n_train + n_test):
        name = f"seq{1 + i % 2}/frame{i + 1:05d}"
        R, c = random_rotation(), RNG.uniform(-10, 10, 3)
        cams.append(dict(name=name, R=R, c=c, f=1650.0 + 10 * i, k=[-0.04, 0.025, 0.0, -0.01, 0.06][i % 5]))
        write_image(scene / f"{name}.png", *img_size)
    header = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"
    for fname, sel in (("dataset_train.txt", cams[:n_train]), ("dataset_test.txt", cams[n_train:])):
        (scene / fname).write_text(header + "".join(
            f"{c['name']}.png {c['c'][0]:.12f} {c['c'][1]:.12f} {c['c'][2]:.12f} {qvec_line(c['R'])}\n" for c in sel))
    # 3D points built from pixel measurements (relative to the frame centre) through the NVM model,
    # reaching the corners of the 1920x1080 frame
    points, obs = [], []
    for ci, c in enumerate(cams):
        for m in ([955.0, 535.0], [-940.0, 520.0], [600.0, -530.0], [-100.0, 20.0], [0.0, -400.0]):
            m = np.array(m)
            xu = (m / c["f"]) * (1 + c["k"] * np.sum((m / c["f"]) ** 2))
            z = RNG.uniform(5, 30)
            X = c["R"].T @ (np.array([xu[0] * z, xu[1] * z, z])) + c["c"]
            points.append(X)
            obs.append((ci, m))
    lines = ["NVM_V3", "", str(len(cams))]
    for c in cams:
        lines.append(f"{c['name']}{nvm_ext} {c['f']:.6f} {qvec_line(c['R'])} "
                     f"{c['c'][0]:.12f} {c['c'][1]:.12f} {c['c'][2]:.12f} {c['k']:.8f} 0")
    lines += ["", str(len(points))]
    for j, (X, (ci, m)) in enumerate(zip(points, obs)):
        lines.append(f"{X[0]:.12f} {X[1]:.12f} {X[2]:.12f} 128 128 128 1 {ci} {j} {m[0]:.6f} {m[1]:.6f}")
    lines += ["", "0", ""]
    (scene / "reconstruction.nvm").write_text("\n".join(lines))
    return cams, points, obs


def test_cambridge_nvm_intrinsics_scaled_to_images(tmp_path):
    src = tmp_path / "cambridge"
    cams, points, obs = make_cambridge(src / "ShopFacade")
    make_cambridge(src / "OldHospital", n_train=2, n_test=1)
    make_cambridge(src / "Street", n_train=1, n_test=1)
    out = tmp_path / "out"
    done = prepare_dataset("cambridge", src, out)
    assert [p.name for p in done] == ["OldHospital", "ShopFacade"]  # Street is not one of the paper's scenes
    assert [p.name for p in prepare_dataset("cambridge", src, tmp_path / "street", scenes=["street"])] == ["Street"]
    ds = load_dataset(out / "ShopFacade")
    assert ds.mapping == [c["name"] + ".png" for c in cams[:3]]
    assert ds.queries == [c["name"] + ".png" for c in cams[3:]]
    s = 1024 / 1920
    for X, (ci, m) in zip(points, obs):
        c = cams[ci]
        name = c["name"] + ".png"
        cam = ds.cameras[name]
        assert (cam.width, cam.height) == (1024, 576)
        np.testing.assert_allclose(cam.params[:3], [c["f"] * s, 512, 288])
        # the measurement, scaled to the distributed image, is where the converted camera projects X
        np.testing.assert_allclose(project_converted(ds, name, X), m * s + [512, 288], atol=0.05)
        # the pose is the dataset's: centre and world->camera rotation
        np.testing.assert_allclose(ds.poses[name].center, c["c"], atol=1e-9)
        np.testing.assert_allclose(ds.poses[name].R, c["R"], atol=1e-9)
    meta = json.loads((out / "ShopFacade" / "pram.json").read_text())
    assert meta["preset"] == "cambridge" and meta["nvm_scale"] == pytest.approx(s)
    assert detect_preset(out) == "cambridge"


def test_cambridge_nvm_at_image_resolution(tmp_path):
    """An NVM whose measurements fit inside the images (e.g. recomputed at that size): no scaling."""
    scene = tmp_path / "KingsCollege"
    cams, points, obs = make_cambridge(scene, img_size=(1920, 1080), nvm_ext=".png")
    ds = load_dataset(prepare_dataset("cambridge", scene, tmp_path / "out")[0])
    for X, (ci, m) in zip(points, obs):
        name = cams[ci]["name"] + ".png"
        np.testing.assert_allclose(project_converted(ds, name, X), m + [960, 540], atol=0.1)


def test_cambridge_scale_rule_and_errors(tmp_path):
    assert cambridge.nvm_scale(np.array([950, 530]), 1024, 576) == pytest.approx(1024 / 1920)
    assert cambridge.nvm_scale(np.array([500, 280]), 1024, 576) == 1.0
    with pytest.raises(PramError, match="cannot tell"):
        cambridge.nvm_scale(np.array([1500, 900]), 1024, 576)
    scene = tmp_path / "StMarysChurch"
    make_cambridge(scene)
    (scene / "reconstruction.nvm").rename(scene / "model.nvm")
    with pytest.raises(PramError, match="reconstruction.nvm"):
        prepare_dataset("cambridge", scene, tmp_path / "out")
    (scene / "model.nvm").rename(scene / "reconstruction.nvm")
    (scene / "seq1" / "frame00001.png").unlink()
    with pytest.raises(PramError, match="missing"):
        prepare_dataset("cambridge", scene, tmp_path / "out")
    (scene / "dataset_test.txt").write_text("Visual Landmark Dataset V1\nheader\n\nseq1/frame00009.png 1 2 3\n")
    with pytest.raises(PramError, match="X Y Z W P Q R"):
        prepare_dataset("cambridge", scene, tmp_path / "out")


# ---------------------------------------------------------------------------------------------
# Aachen Day-Night


def make_aachen(src: Path, reference: str):
    db = {}
    for i in range(3):
        name = f"db/{1000 + i}.jpg"
        R, c = random_rotation(), RNG.uniform(-50, 50, 3)
        db[name] = dict(R=R, c=c, f=80.0 + i, k=[-0.05, 0.02, 0.0][i])
        write_image(src / "images_upright" / name, 96, 64)
    queries = {"query/day/milestone/2010-10-30_17-47-25_73.jpg": "SIMPLE_RADIAL 96 64 90 48 32 -0.01",
               "query/night/nexus5x/IMG_20161227_172626.jpg": "SIMPLE_RADIAL 64 96 70 32 48 0.02"}
    for q in queries:
        write_image(src / "images_upright" / q, *map(int, queries[q].split()[1:3]))
    (src / "queries").mkdir(parents=True)
    (src / "queries" / "day_time_queries_with_intrinsics.txt").write_text(
        "".join(f"{q} {v}\n" for q, v in queries.items() if "/day/" in q))
    (src / "queries" / "night_time_queries_with_intrinsics.txt").write_text(
        "".join(f"{q} {v}\n" for q, v in queries.items() if "/night/" in q))
    models = src / "3D-models"
    if reference == "nvm":
        models.mkdir()
        lines = ["NVM_V3", "", str(len(db))]
        for n, d in db.items():
            lines.append(f"{n} {d['f']} {qvec_line(d['R'])} {' '.join(f'{v:.12f}' for v in d['c'])} {d['k']} 0")
        lines += ["", "0", ""]
        (models / "aachen_cvpr2018_db.nvm").write_text("\n".join(lines))
    else:
        cams = {n: Camera("SIMPLE_RADIAL", 96, 64, np.array([d["f"], 48, 32, d["k"]])) for n, d in db.items()}
        poses = {n: Pose(d["R"], -d["R"] @ d["c"]) for n, d in db.items()}
        write_colmap_text_model(models / "aachen_v_1_1", list(db), cams, poses)
    return db, queries


@pytest.mark.parametrize("reference", ["nvm", "colmap"])
def test_aachen(tmp_path, reference):
    src = tmp_path / "Aachen-Day-Night"
    db, queries = make_aachen(src, reference)
    out = tmp_path / "aachen"
    assert prepare_dataset("aachen", src, out) == [out]
    ds = load_dataset(out)
    assert ds.mapping == sorted(db) and ds.queries == sorted(queries)
    assert not any(q in ds.poses for q in ds.queries)  # no query GT
    for q, line in queries.items():
        assert ds.cameras[q].line().split()[:3] == line.split()[:3]
        np.testing.assert_allclose(ds.cameras[q].params, [float(v) for v in line.split()[3:]])
    for n, d in db.items():
        X = d["R"].T @ np.array([5.0, -3.0, 40.0]) + d["c"]
        x = d["R"] @ (X - d["c"])
        xu = x[:2] / x[2]
        if reference == "nvm":  # NVM: undistorted ray -> distorted by the measurement model, centre = image centre
            expected = distort_by_cubic(xu, d["k"]) * d["f"] + [48, 32]
            tol = 0.05
        else:  # COLMAP SIMPLE_RADIAL by hand
            expected = xu * (1 + d["k"] * xu @ xu) * d["f"] + [48, 32]
            tol = 1e-6
        np.testing.assert_allclose(project_converted(ds, n, X), expected, atol=tol)
    assert detect_preset(out) == "aachen"
    assert json.loads((out / "pram.json").read_text())["reference_kind"] == reference


def test_aachen_submission_and_errors(tmp_path, caplog):
    poses = {"query/day/milestone/a.jpg": Pose(random_rotation(), np.array([1.0, 2.0, 3.0])),
             "query/night/nexus5x/b.jpg": Pose(random_rotation(), np.array([-1.0, 0.5, 9.0]))}
    path = write_submission("aachen", poses, tmp_path / "sub.txt")
    lines = path.read_text().splitlines()
    assert [ln.split()[0] for ln in lines] == ["a.jpg", "b.jpg"]
    for ln, p in zip(lines, poses.values()):
        v = np.array([float(x) for x in ln.split()[1:]])
        back = Pose.from_qt(v[:4], v[4:])
        np.testing.assert_allclose(back.R, p.R, atol=1e-9)
        np.testing.assert_allclose(back.t, p.t, atol=1e-9)
    # from a pose file as `pram localize` writes it
    (tmp_path / "poses.txt").write_text("".join(
        f"{n} {' '.join(map(str, [*p.qvec, *p.t]))}\n" for n, p in poses.items()))
    aachen.submission_from_poses_file(tmp_path / "poses.txt", tmp_path / "sub2.txt")
    assert (tmp_path / "sub2.txt").read_text().split()[0] == "a.jpg"
    with pytest.raises(PramError, match="same file name"):
        aachen.write_submission({"query/day/x.jpg": poses["query/day/milestone/a.jpg"],
                                 "query/night/x.jpg": poses["query/day/milestone/a.jpg"]}, tmp_path / "s.txt")
    with pytest.raises(PramError, match="no online submission"):
        write_submission("7scenes", poses, tmp_path / "s.txt")

    src = tmp_path / "src"
    make_aachen(src, "colmap")
    with pytest.raises(PramError, match="single scene"):
        prepare_dataset("aachen", src, tmp_path / "out", scenes=["db"])
    with pytest.raises(PramError, match="must not contain the source"):
        prepare_dataset("aachen", src, tmp_path)
    (src / "queries" / "night_time_queries_with_intrinsics.txt").unlink()
    with caplog.at_level(logging.WARNING, logger="pram"):
        ds = load_dataset(prepare_dataset("aachen", src, tmp_path / "out")[0])
    assert len(ds.queries) == 1 and "night_time" in caplog.text
    (src / "queries" / "day_time_queries_with_intrinsics.txt").unlink()
    with pytest.raises(PramError, match="no Aachen query list"):
        prepare_dataset("aachen", src, tmp_path / "out")


def test_detect_preset_untagged(tmp_path):
    assert detect_preset(tmp_path) is None
    (tmp_path / "pram.json").write_text('{"preset": "moon"}')
    assert detect_preset(tmp_path) is None


# ---------------------------------------------------------------------------------------------
# pseudo ground truth (--pgt)

SHARED_KITCHEN = Path(__file__).resolve().parents[2] / "shared" / "data" / "7scenes-redkitchen-a"


def pgt_line(name: str, R: np.ndarray, t: np.ndarray, f: float) -> str:
    q = rotmat_to_qvec(R)
    return f"{name} {' '.join(f'{v:.9f}' for v in q)} {' '.join(f'{v:.9f}' for v in t)} {f:g}\n"


def test_7scenes_pgt_gives_poses_and_focal(tmp_path):
    src = tmp_path / "7scenes"
    kf = make_7scenes(src, "redkitchen", train=(1,), test=(2,), frames=3)
    for n in kf:  # the pGT's frames need no KinectFusion pose files
        (src / "redkitchen" / n.replace(".color.png", ".pose.txt")).unlink()
    truth, lines = {}, {"train": "", "test": ""}
    for i, n in enumerate(sorted(kf)):
        R, t, f = random_rotation(), RNG.uniform(-2, 2, 3), 520.0 + i
        truth[n] = (R, t, f)
        lines["train" if n.startswith("seq-01") else "test"] += pgt_line(n, R, t, f)
    pgt = tmp_path / "pgt"
    pgt.mkdir()
    for split, text in lines.items():
        (pgt / f"redkitchen_{split}.txt").write_text(text)
    out = tmp_path / "out"
    prepare_dataset("7scenes", src, out, pgt=pgt)
    ds = load_dataset(out / "redkitchen")
    assert sorted(ds.mapping + ds.queries) == sorted(kf)
    for n, (R, t, f) in truth.items():
        np.testing.assert_allclose(ds.poses[n].R, R, atol=1e-7)
        np.testing.assert_allclose(ds.poses[n].t, t, atol=1e-7)
        np.testing.assert_allclose(ds.cameras[n].params, [f, f, 320, 240])
        X = (R.T @ (np.array([0.1, -0.2, 3.0]) - t))  # 3 m in front of the pGT camera
        np.testing.assert_allclose(project_converted(ds, n, X), [320 + f * 0.1 / 3, 240 - f * 0.2 / 3], atol=1e-6)
    rec = json.loads((out / "redkitchen" / "pram.json").read_text())
    assert rec["truth"] == "pgt" and len(rec["pgt"]) == 2
    # one pGT file for every frame works the same
    (pgt / "all.txt").write_text(lines["train"] + lines["test"])
    prepare_dataset("7scenes", src, tmp_path / "out2", pgt=pgt / "all.txt")
    assert load_dataset(tmp_path / "out2" / "redkitchen").poses.keys() == ds.poses.keys()


def test_7scenes_pgt_errors_leave_nothing_behind(tmp_path):
    src = tmp_path / "7scenes"
    kf = make_7scenes(src, "chess", frames=2)
    names = sorted(kf)
    good = "".join(pgt_line(n, random_rotation(), np.zeros(3), 525.0) for n in names)
    pgt = tmp_path / "chess.txt"
    cases = {
        "lacks a frame": ("".join(good.splitlines(True)[:-1]), f"no pseudo ground truth pose for frame {names[-1]}"),
        "too few fields": (good + "seq-02/frame-000009.color.png 1 0 0 0 0 0\n", r"chess.txt:5: expected"),
        "not a number": (good.replace(" 525", " f525", 1), r"chess.txt:1: non-numeric"),
        "zero quaternion": (f"{names[0]} 0 0 0 0 1 2 3 525\n" + good, r"chess.txt:1: zero quaternion"),
        "negative focal": (good.replace(" 525", " -525", 1), r"chess.txt:1: focal"),
        "twice": (good + good.splitlines(True)[0], r"chess.txt:5: .*already given at .*chess.txt:1"),
    }
    for what, (text, msg) in cases.items():
        pgt.write_text(text)
        with pytest.raises(PramError, match=msg):
            prepare_dataset("7scenes", src, tmp_path / "out", pgt=pgt)
        assert not (tmp_path / "out").exists(), what
    with pytest.raises(PramError, match="not found"):
        prepare_dataset("7scenes", src, tmp_path / "out", pgt=tmp_path / "missing.txt")
    (tmp_path / "empty").mkdir()
    with pytest.raises(PramError, match="chess_train.txt"):
        prepare_dataset("7scenes", src, tmp_path / "out", pgt=tmp_path / "empty")
    pgt.write_text(good)
    with pytest.raises(PramError, match="only"):
        prepare_dataset("cambridge", src, tmp_path / "out", pgt=pgt)


def test_12scenes_pgt_scales_focal_to_the_frame(tmp_path):
    scene = tmp_path / "12scenes" / "apt1" / "kitchen"
    kf = make_12scenes(scene, "sequence0 [frames=2]\n", invalid=())
    pgt = tmp_path / "pgt"
    pgt.mkdir()
    truth = {n: (random_rotation(), RNG.uniform(-2, 2, 3)) for n in kf}
    (pgt / "apt1_kitchen_test.txt").write_text("".join(pgt_line(n, R, t, 580.0) for n, (R, t) in truth.items()))
    out = tmp_path / "out"
    prepare_dataset("12scenes", tmp_path / "12scenes", out, pgt=pgt)
    ds = load_dataset(out / "apt1-kitchen")
    for n, (R, t) in truth.items():
        np.testing.assert_allclose(ds.poses[n].R, R, atol=1e-7)
        np.testing.assert_allclose(ds.cameras[n].params, [580 * 128 / 640, 580 * 128 / 640, 64, 48])
    assert json.loads((out / "apt1-kitchen" / "pram.json").read_text())["truth"] == "pgt"


@pytest.mark.skipif(not (SHARED_KITCHEN / "pgt" / "redkitchen_train.txt").is_file(),
                    reason="needs ../shared/data/7scenes-redkitchen-a (its pgt/ file)")
def test_7scenes_pgt_round_trip_on_the_shared_kitchen(tmp_path):
    """The shared kitchen's pGT file through the converter gives the poses and cameras of its gt/ model."""
    gt = load_dataset(SHARED_KITCHEN)
    src = tmp_path / "7scenes" / "redkitchen"
    frames = sorted(gt.mapping)[:6] + sorted(gt.queries)[:4]
    names = {}
    for i, n in enumerate(frames):  # seq-01 for mapping frames, seq-02 for queries: a raw 7-Scenes layout
        seq = "seq-01" if n in gt.mapping else "seq-02"
        raw = f"{seq}/{n.replace('.color.jpg', '.color.png')}"
        names[raw] = n
        (src / seq).mkdir(parents=True, exist_ok=True)
        (src / raw).symlink_to(SHARED_KITCHEN / "images" / n)
    (src / "TrainSplit.txt").write_text("sequence1\n")
    (src / "TestSplit.txt").write_text("sequence2\n")
    lines = {ln.split()[0]: ln for ln in (SHARED_KITCHEN / "pgt" / "redkitchen_train.txt").read_text().splitlines()}
    pgt = tmp_path / "pgt"
    pgt.mkdir()
    for split, seq in (("train", "seq-01"), ("test", "seq-02")):
        text = "".join(seq + lines["seq-01/" + n.split("/")[1]][len("seq-01"):] + "\n"
                       for n in names if n.startswith(seq))
        (pgt / f"redkitchen_{split}.txt").write_text(text)
    prepare_dataset("7scenes", src.parent, tmp_path / "out", pgt=pgt)
    ds = load_dataset(tmp_path / "out" / "redkitchen")
    assert len(ds.mapping) == 6 and len(ds.queries) == 4
    for raw, n in names.items():
        np.testing.assert_allclose(ds.poses[raw].R, gt.poses[n].R, atol=1e-5)
        np.testing.assert_allclose(ds.poses[raw].t, gt.poses[n].t, atol=1e-5)
        np.testing.assert_allclose(ds.cameras[raw].params, gt.cameras[n].params, atol=1e-6)
