"""map.h5: round trip, validation of bad files, statistics."""
from __future__ import annotations

import h5py
import numpy as np
import pytest

from pram import PramError
from pram.mapfile import (LandmarkMap, compute_landmarks_id, compute_map_id, hierarchical_map_bytes, load_map, map_summary, save_map)


def make_map(rng, P=300, L=5, D=32) -> LandmarkMap:
    labels = np.sort(rng.integers(1, L + 1, P)).astype(np.int32)
    labels[:L] = np.arange(1, L + 1)
    labels = np.sort(labels)
    params = np.zeros((L, 8))
    params[:, :4] = [500, 500, 320, 240]
    m = LandmarkMap(
        map_id="", feature_name="xfeat", descriptor_dim=D, scene_names=["a", "b"],
        xyz=rng.normal(size=(P, 3)) * 10, descriptors=rng.normal(size=(P, D)).astype(np.float16),
        point_landmark=labels, landmark_scene=np.array([0, 0, 0, 1, 1], np.int32)[:L],
        vrf_camera_model=["PINHOLE"] * L, vrf_camera_size=np.tile([640, 480], (L, 1)).astype(np.int32),
        vrf_camera_params=params, vrf_qvec=np.tile([1.0, 0, 0, 0], (L, 1)), vrf_tvec=rng.normal(size=(L, 3)),
        covisibility=np.array([[1, 2, 4], [2, 3, 1]], np.int32), config={"num_landmarks": 3},
        vrf_image_names=[f"a/img{i}.jpg" for i in range(L)])
    m.map_id = compute_map_id(m)
    return m


def assert_edit_and_removal_detected(path, name: str, edit) -> None:
    """load_map refuses the file after `edit(dataset)` changed the stored dataset `name` (checksum),
    and after the dataset was removed (missing)."""
    with h5py.File(path, "r+") as f:
        edit(f[name])
    with pytest.raises(PramError, match="checksum"):
        load_map(path)
    with h5py.File(path, "r+") as f:
        del f[name]
    with pytest.raises(PramError, match=f"missing {name}"):
        load_map(path)


def test_round_trip(tmp_path):
    m = make_map(np.random.default_rng(0))
    path = save_map(m, tmp_path / "map.h5")
    r = load_map(path)
    assert r.map_id == m.map_id and r.feature_name == "xfeat" and r.scene_names == ["a", "b"]
    assert np.allclose(r.xyz, m.xyz, atol=1e-5 * np.abs(m.xyz).max())  # float32 on disk
    assert r.descriptors.dtype == np.float16 and np.array_equal(r.descriptors, m.descriptors)
    assert np.array_equal(r.point_landmark, m.point_landmark)
    for k in ("landmark_scene", "vrf_camera_size", "vrf_camera_params", "vrf_qvec", "vrf_tvec", "covisibility"):
        assert np.array_equal(getattr(r, k), getattr(m, k)), k
    assert r.vrf_camera_model == m.vrf_camera_model and r.vrf_image_names == m.vrf_image_names
    assert r.config == {"num_landmarks": 3}
    cam = r.vrf_camera(2)
    assert cam.model.name == "PINHOLE" and cam.width == 640 and np.allclose(cam.params, [500, 500, 320, 240])
    assert compute_map_id(r) == m.map_id  # the id is a function of the stored content


def test_landmarks_id_follows_labels_not_pruning(tmp_path):
    ids, labels = np.arange(100), np.repeat([1, 2, 3, 4], 25)
    key = compute_landmarks_id("xfeat", {"a": (ids, labels)})
    shuffled = np.random.default_rng(0).permutation(100)
    assert compute_landmarks_id("xfeat", {"a": (ids[shuffled], labels[shuffled])}) == key
    moved = labels.copy()
    moved[0] = 2
    assert compute_landmarks_id("xfeat", {"a": (ids, moved)}) != key
    assert compute_landmarks_id("aliked", {"a": (ids, labels)}) != key
    # two maps of the same landmarks with different kept points: different map_id, same recognizer key
    m = make_map(np.random.default_rng(0))
    m.landmarks_id = key
    pruned = make_map(np.random.default_rng(0), P=200)
    pruned.landmarks_id = key
    a, b = load_map(save_map(m, tmp_path / "a.h5")), load_map(save_map(pruned, tmp_path / "b.h5"))
    assert a.map_id != b.map_id and a.recognizer_key == b.recognizer_key == key


def test_unsorted_points_are_grouped(tmp_path):
    rng = np.random.default_rng(1)
    m = make_map(rng)
    perm = rng.permutation(m.num_points)
    m.xyz, m.descriptors, m.point_landmark = m.xyz[perm], m.descriptors[perm], m.point_landmark[perm]
    r = load_map(save_map(m, tmp_path / "map.h5"))
    assert np.all(np.diff(r.point_landmark) >= 0)
    for l in range(1, m.num_landmarks + 1):
        a = np.sort(m.xyz[m.point_landmark == l].astype(np.float32), axis=0)
        b = np.sort(r.xyz[r.landmark_points(l)].astype(np.float32), axis=0)
        assert np.array_equal(a, b)


def test_vrf_flags_round_trip(tmp_path):
    """Maps that keep pruned points flag which ones form each VRF; the flags follow the points through
    the grouping by landmark, are part of the checksum, and make the file version 3."""
    rng = np.random.default_rng(3)
    m = make_map(rng)
    perm = rng.permutation(m.num_points)
    m.xyz, m.descriptors, m.point_landmark = m.xyz[perm], m.descriptors[perm], m.point_landmark[perm]
    m.point_in_vrf = rng.random(m.num_points) < 0.6
    m.map_id = compute_map_id(m)
    path = save_map(m, tmp_path / "map.h5")
    r = load_map(path)
    with h5py.File(path) as f:
        assert int(f.attrs["version"]) == 3
    assert r.map_id == m.map_id != compute_map_id(make_map(np.random.default_rng(3)))
    for lab in range(1, m.num_landmarks + 1):
        want = np.sort(m.xyz[(m.point_landmark == lab) & m.point_in_vrf].astype(np.float32), axis=0)
        got = np.sort(r.xyz[r.vrf_points(lab)].astype(np.float32), axis=0)
        assert np.array_equal(want, got)
        assert set(r.vrf_points(lab)) < set(r.landmark_points(lab))
    # a map without flags: every point is a VRF point
    plain = load_map(save_map(make_map(np.random.default_rng(3)), tmp_path / "plain.h5"))
    assert plain.point_in_vrf is None and np.array_equal(plain.vrf_points(2), plain.landmark_points(2))
    assert_edit_and_removal_detected(path, "point_in_vrf", lambda d: d.__setitem__(0, 1 - d[0]))  # a flipped flag
    m.point_in_vrf = m.point_in_vrf[:-1]
    with pytest.raises(PramError, match="VRF points"):
        save_map(m, tmp_path / "bad.h5")


def test_truncated_file(tmp_path):
    path = save_map(make_map(np.random.default_rng(2)), tmp_path / "map.h5")
    data = path.read_bytes()
    for n in (100, len(data) // 2, len(data) - 50):
        bad = tmp_path / f"trunc{n}.h5"
        bad.write_bytes(data[:n])
        with pytest.raises(PramError, match="pram map"):
            load_map(bad)


def test_foreign_hdf5(tmp_path):
    path = tmp_path / "features.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("keypoints", data=np.zeros((3, 2)))
    with pytest.raises(PramError, match="not a pram landmark map"):
        load_map(path)


def test_text_file_and_missing(tmp_path):
    path = tmp_path / "map.h5"
    path.write_text("hello, I am not a map\n")
    with pytest.raises(PramError, match="not a readable pram map"):
        load_map(path)
    with pytest.raises(PramError, match="not found"):
        load_map(tmp_path / "nothing.h5")


def test_wrong_version_and_damage(tmp_path):
    path = save_map(make_map(np.random.default_rng(3)), tmp_path / "map.h5")
    with h5py.File(path, "a") as f:
        f.attrs["version"] = 99
    with pytest.raises(PramError, match="version 99"):
        load_map(path)
    path = save_map(make_map(np.random.default_rng(3)), tmp_path / "map2.h5")
    with h5py.File(path, "a") as f:
        f["xyz"][0, 0] += 1.0
    with pytest.raises(PramError, match="checksum"):
        load_map(path)
    path = save_map(make_map(np.random.default_rng(3)), tmp_path / "map3.h5")
    with h5py.File(path, "a") as f:
        del f["covisibility"]
    with pytest.raises(PramError, match="missing covisibility"):
        load_map(path)


def test_views_and_report_name_each_point_count(tmp_path):
    """One name per count: the 3D view, the top-down view and the report say kept (VRF points, landmark-wise
    matching) and stored (map.h5, the refinement's too), as map_stats.json does."""
    from pram.landmarks.viz import landmark_figure, write_topdown_png
    from pram.report import metrics_table
    m = make_map(np.random.default_rng(5))
    m.point_in_vrf = np.arange(m.num_points) % 4 > 0  # a quarter pruned, stored for the refinement
    title = landmark_figure(m).layout.title.text
    assert "225 points kept (landmark-wise matching), 300 stored (refinement)" in title
    up = np.array([0.0, 0.0, 1.0])
    write_topdown_png(tmp_path / "top.png", m, [up, up], removed=[np.zeros((40, 3)), np.zeros((35, 3))])
    assert (tmp_path / "top.png").stat().st_size > 0
    metrics = {"num_localized": 1, "num_queries": 1, "median_translation_m": 0.01, "median_rotation_deg": 0.1,
               "recall": {"0.05m_5deg": 1.0}, "map": {"landmarks": 5, "vrfs": 5, "points3d_kept": 225,
                                                      "points3d_stored": 300},
               "map_bytes": 1000, "timing_ms": {"total": 10.0}}
    table = metrics_table(metrics)
    assert "points kept (landmark-wise matching, in the VRFs)</th><td>225<" in table
    assert "points stored (map.h5: the kept ones and the pruned ones the refinement uses)</th><td>300<" in table


def test_stats():
    m = make_map(np.random.default_rng(4))
    s = map_summary(m)
    assert s["landmarks"] == 5 and s["vrfs"] == 5 and s["points3d_stored"] == 300 == s["points3d_kept"]
    m.point_in_vrf = np.arange(m.num_points) % 3 > 0  # a third pruned, kept for the refinement
    s = map_summary(m)
    assert s["points3d_stored"] == 300 and s["points3d_kept"] == 200 == m.num_points_kept
    h = hierarchical_map_bytes(num_keypoints=3000, num_observations=1000, num_points=200, num_images=10,
                               descriptor_dim=64)
    assert h["keypoints"] == 3000 * 4  # every reference keypoint, registered or not
    assert h["local_descriptors"] == 1000 * 128  # only those of the keypoints with a 3D point
    assert h["global_descriptors"] == 10 * 4096 * 2
    assert h["points3d"] == 200 * 24 + 1000 * 8
    assert h["total"] == h["keypoints"] + h["local_descriptors"] + h["global_descriptors"] + h["points3d"]
    every = hierarchical_map_bytes(3000, 1000, 200, 10, 64, all_descriptors=True)
    assert every["local_descriptors"] == 3000 * 128 and every["total"] == h["total"] + 2000 * 128
    with pytest.raises(ValueError):
        hierarchical_map_bytes(10, 11, 5, 1, 64)
