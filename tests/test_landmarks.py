"""Landmark map: filter, up direction, clustering, descriptor medoid, VRFs, pruning, full build."""
from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pycolmap
import pytest

from pram import PramError
from pram.config import LandmarkConfig
from pram.geometry import rotmat_to_qvec
from pram.landmarks.build import build_landmark_map
from pram.landmarks.cluster import choose_num_landmarks, cluster_points
from pram.landmarks.covisibility import covisibility
from pram.landmarks.descriptors import medoid_index, point_descriptors
from pram.landmarks.filter import distance_outliers, filter_points, keep_mask, variance_share
from pram.landmarks.ground import clustering_features, estimate_up, ground_basis, project_to_ground, viewing_directions
from pram.landmarks.prune import make_projector, prune_landmark, prune_landmark_to_coverage, radius_steps
from pram.landmarks.vrf import image_order, landmark_image_counts, select_vrfs
from pram.mapfile import load_map
from pram.work import WorkDir
from helpers import look_at_rt as look_at


def rot(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = np.radians(deg)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


# ---------------------------------------------------------------------------------------------
# filter


def test_filter_removes_isolated_points_keeps_surface():
    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(0, 4, (2000, 2)), rng.normal(0, 0.01, 2000)]
    outliers = np.array([[2, 2, 1.5], [1, 3, -2.0], [8, 8, 0.0]])
    xyz = np.vstack([plane, outliers])
    keep = filter_points(xyz, 20, 0.2)
    assert not keep[-3:].any()
    assert keep[:2000].mean() > 0.98
    v = variance_share(xyz, 20)
    assert np.all((v >= 0) & (v < 20 / 21))
    # scale free
    assert np.allclose(variance_share(xyz * 37.0, 20), v)


def _room_with_far_cloud(seed=3):
    """Four walls of a 6 x 4 m room, 3 m high, densely seen, and a diffuse cloud of 300 wrong points
    spread over a 100 m box under it (what matches across repeated textures triangulate to)."""
    rng = np.random.default_rng(seed)
    walls = []
    for x0, y0, x1, y1 in ((0, 0, 6, 0), (6, 0, 6, 4), (6, 4, 0, 4), (0, 4, 0, 0)):
        s, h = rng.uniform(0, 1, 2500), rng.uniform(0, 3, 2500)
        walls.append(np.c_[x0 + s * (x1 - x0), y0 + s * (y1 - y0), h] + rng.normal(0, 0.005, (2500, 3)))
    cloud = np.c_[rng.uniform(-50, 50, (300, 2)), rng.uniform(-40, -5, 300)]
    return np.vstack(walls), cloud


def test_distance_rule_drops_a_diffuse_far_cloud_the_covariance_test_keeps():
    room, cloud = _room_with_far_cloud()
    xyz = np.vstack([room, cloud])
    covariance_only = filter_points(xyz, 20, 0.2)
    assert covariance_only[len(room):].mean() > 0.8  # scale free: the cloud is as regular as the room
    keep, far = keep_mask(xyz, LandmarkConfig())
    assert far == len(cloud) - (~covariance_only[len(room):]).sum()
    assert not keep[len(room):].any()
    assert keep[:len(room)].mean() > 0.98
    # 0 turns the rule off: the paper's filter alone
    assert np.array_equal(keep_mask(xyz, LandmarkConfig(filter_max_distance_factor=0))[0], covariance_only)
    # scale free as well: the same points at another unit
    assert np.array_equal(distance_outliers(xyz * 0.01, 20, 10.0), distance_outliers(xyz, 20, 10.0))
    assert not distance_outliers(room, 20, 10.0).any()  # a scene without such a cloud loses nothing


def test_auto_landmarks_without_the_far_cloud_have_no_handful_of_points():
    room, cloud = _room_with_far_cloud()
    xyz = np.vstack([room, cloud])
    rng = np.random.default_rng(4)
    # 40 images, each seeing a contiguous stretch of the walls (and a few cloud points)
    order = np.argsort(np.arctan2(xyz[:, 1] - 2, xyz[:, 0] - 3))
    obs_point, obs_image = [], []
    for i in range(40):
        seen = order[np.arange(i * 250, i * 250 + 1500) % len(order)]
        obs_point.append(seen)
        obs_image.append(np.full(len(seen), i))
    obs_point, obs_image = np.concatenate(obs_point), np.concatenate(obs_image)

    def landmark_sizes(keep):
        idx = np.nonzero(keep)[0]
        remap = -np.ones(len(xyz), np.int64)
        remap[idx] = np.arange(len(idx))
        sel = remap[obs_point] >= 0
        cfg = LandmarkConfig(auto_min_support=128)
        _, labels, _ = choose_num_landmarks(xyz[idx, :2], remap[obs_point][sel], obs_image[sel], 40, cfg)
        return np.bincount(labels)

    before = landmark_sizes(filter_points(xyz, 20, 0.2))
    after = landmark_sizes(keep_mask(xyz, LandmarkConfig())[0])
    assert before.min() < 64  # the cloud takes landmarks of its own
    assert after.min() >= 64 and len(after) >= 4


# ---------------------------------------------------------------------------------------------
# up direction


@pytest.mark.parametrize("flat", [True, False])
def test_up_direction_recovers_known_rotation(flat):
    rng = np.random.default_rng(1)
    Rw = rot([0.3, -0.8, 0.5], 70)  # world_new = Rw @ world_zup
    Rs, cs = [], []
    for k in range(40):
        c = np.array([rng.uniform(-3, 3), rng.uniform(-3, 3), 1.6 + (rng.normal(0, 0.02) if flat else rng.uniform(-1, 1))])
        target = c + np.array([np.cos(k), np.sin(k), rng.uniform(-0.3, 0.3)])
        R, t = look_at(c, target)
        R = rot(rng.normal(size=3), rng.uniform(0, 8)) @ R  # hand-held roll / pitch noise
        # express in the rotated world: x_cam = R x = R Rw^T x_new
        Rs.append(R @ Rw.T)
        cs.append(Rw @ c)
    up, how = estimate_up(np.stack(Rs), np.stack(cs))
    true_up = Rw @ np.array([0, 0, 1.0])
    assert np.degrees(np.arccos(np.clip(up @ true_up, -1, 1))) < (1.0 if flat else 4.0)
    assert how == ("plane" if flat else "mean_up")
    # ground projection removes the height: points on a vertical line collapse
    line = np.stack([Rw @ np.array([1.0, 2.0, h]) for h in np.linspace(0, 3, 5)])
    xy = project_to_ground(line, up)
    assert np.ptp(xy, axis=0).max() < 0.1


# ---------------------------------------------------------------------------------------------
# clustering


@pytest.mark.parametrize("method", ["birch", "kmeans"])
@pytest.mark.parametrize("n", [4, 16])
def test_clustering_requested_number_and_compact(method, n):
    rng = np.random.default_rng(2)
    xy = rng.uniform(0, 10, (4000, 2))
    labels = cluster_points(xy, n, method)
    assert len(np.unique(labels)) == n and labels.min() == 0 and labels.max() == n - 1
    # compact: each cluster's radius is far below the scene's and near that of an equal-area disc
    spread = [np.sqrt(((xy[labels == l] - xy[labels == l].mean(0)) ** 2).sum(1).mean()) for l in range(n)]
    disc_rms = np.sqrt(100 / (np.pi * n) / 2)  # rms radius of a disc of area 100 / n
    assert max(spread) < 2.0 * disc_rms
    assert np.median(spread) < 1.3 * disc_rms


def test_birch_separates_blobs():
    rng = np.random.default_rng(3)
    centres = np.array([[0, 0], [10, 0], [0, 10], [10, 10], [5, 20]])
    xy = np.concatenate([c + rng.normal(0, 0.5, (300, 2)) for c in centres])
    labels = cluster_points(xy, 5, "birch")
    for b in range(5):
        assert len(np.unique(labels[b * 300:(b + 1) * 300])) == 1
    assert len(np.unique(labels)) == 5


def test_ward_input_stays_bounded_for_a_tree_of_many_subclusters(monkeypatch):
    """A tree of more subclusters than cluster._MAX_WARD_SUBCLUSTERS is grouped before Ward, whose
    distance matrix is quadratic in its input: the input stays bounded and the blobs are still found."""
    import sklearn.cluster

    from pram.landmarks import cluster

    monkeypatch.setattr(cluster, "_MAX_WARD_SUBCLUSTERS", 60)
    monkeypatch.setattr(cluster, "_MAX_WARD_POINTS", 100)
    sizes = []
    fit = sklearn.cluster.AgglomerativeClustering.fit

    def recording_fit(self, X, y=None):
        sizes.append(len(X))
        return fit(self, X, y)

    monkeypatch.setattr(sklearn.cluster.AgglomerativeClustering, "fit", recording_fit)
    rng = np.random.default_rng(3)
    centres = np.array([[0, 0, 0, 0], [10, 0, 2, 0], [0, 10, 0, 2], [10, 10, -2, 0], [5, 20, 0, -2]], float)
    xy = np.concatenate([c + rng.normal(0, 0.5, (400, 4)) for c in centres])
    tree = cluster.fit_birch_tree(xy, 5, threshold=0.3)
    assert len(tree.subcluster_centers_) > 3 * 60  # many more than the cap
    labels = cluster.birch_labels(tree, xy, 5)
    assert sizes and max(sizes) <= 60 + 100
    for b in range(5):
        assert len(np.unique(labels[b * 400:(b + 1) * 400])) == 1
    assert len(np.unique(labels)) == 5
    # more landmarks asked for than the cap allows groups: three groups each
    sizes = np.bincount(cluster.tree_subclusters(tree, xy), minlength=len(tree.subcluster_centers_))
    assert cluster.ward_groups(tree.subcluster_centers_, sizes).max() + 1 == 60
    assert cluster.ward_groups(tree.subcluster_centers_, sizes, num_clusters=50).max() + 1 == 150


def test_auto_landmarks_keeps_support():
    rng = np.random.default_rng(4)
    xy = rng.uniform(0, 20, (6000, 2))
    # 30 "images", each observing the points within 4 units of its position
    cams = rng.uniform(0, 20, (30, 2))
    op, oi = [], []
    for i, c in enumerate(cams):
        idx = np.nonzero(np.linalg.norm(xy - c, axis=1) < 4)[0]
        op.append(idx)
        oi.append(np.full(len(idx), i))
    op, oi = np.concatenate(op), np.concatenate(oi)
    n, labels, trials = choose_num_landmarks(xy, op, oi, 30, LandmarkConfig(auto_min_support=150, auto_support_share=0.9))
    assert 4 <= n <= 6000 // 150
    assert len(np.unique(labels)) == n
    assert trials and trials[0]["ok"]
    tried = [t["landmarks"] for t in trials]
    assert tried == sorted(tried)
    # a stricter support asks for coarser landmarks
    n2, _, _ = choose_num_landmarks(xy, op, oi, 30, LandmarkConfig(auto_min_support=400, auto_support_share=0.9))
    assert n2 <= n


# ---------------------------------------------------------------------------------------------
# descriptors, VRFs, covisibility


def test_medoid_hand_made():
    # 1-D descriptors 0, 1, 2, 10: median distances to the others are 2, 1, 2, 9 -> index 1
    d = np.array([[0.0], [1.0], [2.0], [10.0]])
    assert medoid_index(d) == 1
    # the same in 3-D with an outlier listed first
    d3 = np.array([[9, 9, 9], [1, 0, 0], [1.1, 0.1, 0], [0.9, 0, 0.1], [1.0, 0.05, 0.05]])
    assert medoid_index(d3) == 4
    assert medoid_index(np.array([[1.0, 2.0]])) == 0
    # grouped version
    desc = np.concatenate([d, np.array([[5.0], [7.0]])])
    out = point_descriptors(desc.astype(np.float32), np.array([0, 4, 6]))
    assert out[0, 0] == 1.0 and out[1, 0] == 5.0


def test_vrf_and_covisibility():
    labels = np.array([0, 0, 0, 1, 1])
    # image 0 sees points 0, 1, 3; image 1 sees 0, 1, 2; image 2 sees 3, 4
    op = np.array([0, 1, 3, 0, 1, 2, 3, 4])
    oi = np.array([0, 0, 0, 1, 1, 1, 2, 2])
    counts = landmark_image_counts(labels, op, oi, 2, 3)
    assert counts.tolist() == [[2, 3, 0], [1, 0, 2]]
    assert select_vrfs(counts).tolist() == [1, 2]
    assert [o.tolist() for o in image_order(counts)] == [[1, 0], [2, 0]]
    assert covisibility(counts, min_points=1).tolist() == [[1, 2, 1]]
    assert covisibility(counts, min_points=2).tolist() == []


# ---------------------------------------------------------------------------------------------
# pruning


def _pinhole(f=500.0, w=640, h=480):
    return pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId.PINHOLE, f, w, h)


def test_pruning_removes_exactly_the_overlapping_points():
    cam = _pinhole()
    R1, t1 = np.eye(3), np.zeros(3)  # F1 at the origin looking down +z
    R2, t2 = np.eye(3), np.array([-2.0, 0, 0])  # F2 shifted: it sees x in [0.6, 3.4] at depth 5
    p1 = make_projector(cam, R1, t1)
    p2 = make_projector(cam, R2, t2)
    px = 5.0 / 500.0  # one pixel at depth 5, in world units
    xyz = np.array([
        [-1.5, 0, 5], [-0.5, 0, 5], [0.0, 1, 5], [0.5, -1, 5],  # P1-P4: F1 only
        [1.0, 0, 5],  # P5: seen by F1 and F2
        [1.0 + 10 * px, 0, 5],  # P6: F2 only, 10 px from P5 in F1 -> dropped
        [1.0, 60 * px, 5],  # P7: F2 only, 60 px from every F1 point -> kept
        [1.0 + 20 * px, 0, 5],  # P8: F2 only, 10 px from (dropped) P6 but 20 px from P5 -> dropped
        [3.2, 0, 5],  # P9: F2 only, outside F1's image -> kept
        [1.0, 60 * px + 5 * px, 5],  # P10: F2 only, 5 px from P7, both kept at step 2 -> kept
    ])
    seen1 = np.array([0, 1, 2, 3, 4])
    seen2 = np.array([4, 5, 6, 7, 8, 9])
    keep = prune_landmark(xyz, [seen1, seen2], [p1, p2], radius=25.0)
    assert np.nonzero(~keep)[0].tolist() == [5, 7]
    # with a 15 px radius P8 (20 px from P5) survives
    keep15 = prune_landmark(xyz, [seen1, seen2], [p1, p2], radius=15.0)
    assert np.nonzero(~keep15)[0].tolist() == [5]
    # a third image: P11 seen only by F3 and 3 px from the kept P7 in F2 -> dropped
    p3 = make_projector(cam, np.eye(3), np.array([-2.0, 0, 1.0]))
    xyz3 = np.vstack([xyz, [1.0, 63 * px, 5]])
    keep3 = prune_landmark(xyz3, [seen1, seen2, np.array([10])], [p1, p2, p3], radius=25.0)
    assert np.nonzero(~keep3)[0].tolist() == [5, 7, 10]

    # the smallest radius after which F1 (keeps its 5 points) observes the asked share of the kept
    radii = [5.0, 15.0, 25.0]
    for share, want_r, want_kept in ((0.5, 5.0, 10), (0.55, 15.0, 9), (0.6, 25.0, 8), (0.7, 25.0, 8)):
        k, r = prune_landmark_to_coverage(xyz, [seen1, seen2], [p1, p2], radii, share)
        assert (r, int(k.sum())) == (want_r, want_kept), share
    assert np.array_equal(prune_landmark_to_coverage(xyz, [seen1, seen2], [p1, p2], radii, 0.6)[0], keep)
    steps = radius_steps(5.0, 25.0)
    assert steps[0] == 5.0 and steps[-1] == 25.0 and np.allclose(np.diff(steps[:-1]) / steps[:-2], 0.25)
    assert radius_steps(5.0, 5.0) == [5.0]


# ---------------------------------------------------------------------------------------------
# full build on a synthetic reconstruction


def _prune_by_pairs(xyz, image_points, projectors, radius):
    """The pruning rule read literally (paper Sec. 3.2): at step i each undecided point it observes is
    projected into every earlier image and dropped within radius of a point kept at that step."""
    keep, decided, kept_at = np.zeros(len(xyz), bool), np.zeros(len(xyz), bool), []
    for i, pts in enumerate(image_points):
        cand = np.asarray(pts, np.int64)[~decided[np.asarray(pts, np.int64)]]
        ok = np.ones(len(cand), bool)
        for j in range(i):
            uv_kept, valid_kept = projectors[j](xyz[kept_at[j]])
            uv, valid = projectors[j](xyz[cand])
            for n in np.nonzero(valid & ok)[0]:
                d = np.linalg.norm(uv_kept[valid_kept] - uv[n], axis=1)
                ok[n] = not (len(d) and d.min() < radius)
        keep[cand[ok]] = True
        decided[cand] = True
        kept_at.append(cand[ok])
    return keep


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_pruning_matches_the_pairwise_rule_on_random_landmarks(seed):
    """The one-query-per-image pruning decides every point as the pairwise rule does, for several radii
    and through prune_landmark_to_coverage's shared projections."""
    rng = np.random.default_rng(seed)
    cam = _pinhole()
    M, n_img = 400, 12
    xyz = np.c_[rng.uniform(-2, 2, (M, 2)), rng.uniform(4, 8, M)]
    projectors, image_points = [], []
    for _ in range(n_img):
        t = np.r_[rng.uniform(-1.5, 1.5, 2), rng.uniform(-1, 1)]
        projectors.append(make_projector(cam, np.eye(3), -t))
        _, valid = projectors[-1](xyz)
        seen = np.nonzero(valid & (rng.random(M) < 0.4))[0]
        image_points.append(seen)
    order = np.argsort([-len(s) for s in image_points], kind="stable")
    image_points = [image_points[i] for i in order]
    projectors = [projectors[i] for i in order]
    for radius in (3.0, 12.0, 40.0):
        want = _prune_by_pairs(xyz, image_points, projectors, radius)
        got = prune_landmark(xyz, image_points, projectors, radius)
        assert 0 < want.sum() < M
        assert np.array_equal(got, want), radius
    keep, r = prune_landmark_to_coverage(xyz, image_points, projectors, [3.0, 12.0, 40.0], 0.45)
    assert np.array_equal(keep, _prune_by_pairs(xyz, image_points, projectors, r))


def synthetic_scene(tmp: Path, rng, world_R=np.eye(3), prefix="", n_cams=24, dim=32):
    """A 10 x 8 room (walls with random points, z up before world_R), cameras walking around at eye
    height looking at the walls; features.h5 with per-point descriptors plus noise."""
    rec = pycolmap.Reconstruction()
    cam = _pinhole(400.0, 640, 480)
    rec.add_camera_with_trivial_rig(cam)
    pts = []
    for _ in range(2500):
        side = rng.integers(4)
        u, h = rng.uniform(0, 1), rng.uniform(0, 2.5)
        pts.append([[u * 10, 0, h], [10, u * 8, h], [u * 10, 8, h], [0, u * 8, h]][side])
    pts = np.asarray(pts) + rng.normal(0, 0.01, (len(pts), 3))
    pts = np.vstack([pts, [[5, 4, 20.0], [5, 4, -15.0]]])  # two gross outliers
    base_desc = rng.normal(size=(len(pts), dim)).astype(np.float32)
    obs = {j: [] for j in range(len(pts))}
    feats = {}
    for k in range(n_cams):
        a = 2 * np.pi * k / n_cams
        c = np.array([5 + 2.5 * np.cos(a), 4 + 2 * np.sin(a), 1.6])
        R, t = look_at(c, c + np.array([np.cos(a), np.sin(a), 0.0]))
        pc = pts @ R.T + t
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = pc[:, :2] / z[:, None] * 400 + np.array([320, 240])
        vis = np.nonzero((z > 0.3) & (uv[:, 0] > 0) & (uv[:, 0] < 640) & (uv[:, 1] > 0) & (uv[:, 1] < 480)
                         & (z < 9))[0]
        vis = vis[rng.random(len(vis)) < 0.7]
        vis = np.append(vis, [len(pts) - 2, len(pts) - 1])  # outliers "seen" everywhere
        kp = uv[vis].copy()
        kp[-2:] = rng.uniform(0, 480, (2, 2))
        Rn = R @ world_R.T
        image = pycolmap.Image(name=f"{prefix}img{k:03d}.jpg", keypoints=kp.astype(np.float64), camera_id=1,
                               image_id=k + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(Rn), t))
        d = base_desc[vis] + rng.normal(0, 0.1, (len(vis), dim)).astype(np.float32)
        feats[image.name] = (kp - 0.5, d)
        for i, j in enumerate(vis):
            obs[j].append((k + 1, i))
    for j, el in obs.items():
        if len(el) >= 2:
            track = pycolmap.Track()
            for iid, p2d in el:
                track.add_element(iid, p2d)
            rec.add_point3D(world_R @ pts[j], track)
    return rec, feats


def write_features(path: Path, feats: dict):
    with h5py.File(path, "a") as f:
        f.attrs["features"] = "synthetic"
        f.attrs["descriptor_dim"] = next(iter(feats.values()))[1].shape[1]
        for name, (kp, d) in feats.items():
            g = f.create_group(name)
            g.create_dataset("keypoints", data=kp.astype(np.float32))
            g.create_dataset("scores", data=np.ones(len(kp), np.float32))
            g.create_dataset("descriptors", data=d.T.astype(np.float32))
            g.create_dataset("image_size", data=np.array([640, 480], np.int32))


def test_build_landmark_map_multi_scene(tmp_path):
    rng = np.random.default_rng(5)
    rec_a, fa = synthetic_scene(tmp_path, rng, world_R=rot([1, 2, 0.5], 50), prefix="a/")
    rec_b, fb = synthetic_scene(tmp_path, rng, prefix="b/", n_cams=16)
    write_features(tmp_path / "features.h5", {**fa, **fb})
    cfg = LandmarkConfig(num_landmarks=6)
    work = tmp_path / "work"
    stats = build_landmark_map({"a": rec_a, "b": rec_b}, tmp_path / "features.h5", WorkDir(work), cfg, "synthetic")
    for f in ("map.h5", "point_labels.h5", "map_stats.json", "landmarks.html", "landmarks_topdown.png"):
        assert (work / f).is_file(), f
    assert json.loads((work / "map_stats.json").read_text())["landmarks"] == 12
    m = load_map(work / "map.h5")
    assert m.num_landmarks == 12 and stats["vrfs"] == 12
    assert sorted(np.unique(m.point_landmark)) == list(range(1, 13))
    assert m.landmark_scene.tolist() == [0] * 6 + [1] * 6
    assert stats["points3d_filtered"] < stats["points3d_reconstructed"]  # the outliers went
    assert stats["points3d_kept"] < stats["points3d_filtered"]  # pruning removed some
    # the pruned points stay for the refinement, flagged out of their VRF
    assert stats["points3d_stored"] == m.num_points == stats["points3d_filtered"]
    assert int(m.point_in_vrf.sum()) == stats["points3d_kept"]
    for lab in range(1, m.num_landmarks + 1):
        vrf = m.vrf_points(lab)
        assert 0 < len(vrf) <= len(m.landmark_points(lab)) and np.all(m.point_landmark[vrf] == lab)
    assert m.descriptor_encoding == cfg.descriptor_encoding and m.descriptors.shape == (m.num_points, 32)
    assert m.descriptors.dtype == (np.float16 if cfg.descriptor_encoding == "float16" else np.float32)
    for s in stats["scenes"].values():
        assert s["vrf_coverage_kept_min"] >= 0.5
        assert 5.0 <= s["prune_radius_px_min"] <= s["prune_radius_px_median"] <= s["prune_radius_px_max"] <= 25.0
    assert stats["vrf_coverage_kept_min"] == min(s["vrf_coverage_kept_min"] for s in stats["scenes"].values())
    # the up direction of the rotated scene was found
    assert np.allclose(stats["scenes"]["a"]["up"], rot([1, 2, 0.5], 50) @ [0, 0, 1], atol=0.02)
    assert stats["map_bytes"] == (work / "map.h5").stat().st_size
    assert 0 < stats["ratio"] < 1
    html = (work / "landmarks.html").read_text()
    assert "<script src=\"http" not in html and "Plotly" in html and len(html) > 1_000_000  # plotly.js inlined
    with h5py.File(work / "point_labels.h5") as f:
        assert set(f) == {"a", "b"}
        assert f["b/labels"][()].min() >= 7
        assert len(f["a/point3D_ids"]) == stats["scenes"]["a"]["points3d_filtered"]
    # VRF pose is that of the named image
    i = 0
    im = rec_a.find_image_with_name(m.vrf_image_names[i])
    assert np.allclose(m.vrf_qvec[i], rotmat_to_qvec(im.cam_from_world().rotation.matrix()))


def test_build_auto_and_bad_input(tmp_path):
    rng = np.random.default_rng(6)
    rec, feats = synthetic_scene(tmp_path, rng)
    write_features(tmp_path / "features.h5", feats)
    stats = build_landmark_map({"s": rec}, tmp_path / "features.h5", WorkDir(tmp_path / "w"),
                               LandmarkConfig(num_landmarks="auto", auto_min_support=100), "synthetic")
    assert stats["scenes"]["s"]["auto_trials"]
    assert stats["landmarks"] >= 4
    # each step's seconds, per scene and for the map as a whole (benchmarks/landmark_stage.py reads them)
    steps = stats["scenes"]["s"]["timings_s"]
    assert set(steps) == {"model_arrays", "filter", "landmarks", "pruning", "descriptors", "coverage"}
    assert set(stats["timings_s"]) == {"assemble", "encode_and_write", "pictures"}
    assert all(v >= 0 for v in [*steps.values(), *stats["timings_s"].values()])
    assert sum(steps.values()) <= stats["seconds"]
    assert json.loads((tmp_path / "w" / "map_stats.json").read_text())["timings_s"] == stats["timings_s"]
    with pytest.raises(PramError):
        build_landmark_map({"s": rec}, tmp_path / "missing.h5", WorkDir(tmp_path / "w"), LandmarkConfig(), "x")
    with pytest.raises(PramError):
        build_landmark_map({"s": rec}, tmp_path / "features.h5", WorkDir(tmp_path / "w"),
                           LandmarkConfig(num_landmarks="many"), "x")


def test_build_with_int8_descriptors_keeps_the_landmarks_and_shrinks_the_map(tmp_path):
    rng = np.random.default_rng(5)
    rec, feats = synthetic_scene(tmp_path, rng, prefix="a/", dim=64)
    write_features(tmp_path / "features.h5", feats)
    stats = {}
    for enc in ("float16", "int8"):
        cfg = LandmarkConfig(num_landmarks=4, descriptor_encoding=enc)
        stats[enc] = build_landmark_map({"a": rec}, tmp_path / "features.h5", WorkDir(tmp_path / enc), cfg, "synthetic")
    f16, i8 = stats["float16"], stats["int8"]
    assert i8["descriptor_encoding"] == "int8" and f16["descriptor_encoding"] == "float16"
    assert i8["landmarks_id"] == f16["landmarks_id"] and i8["map_id"] != f16["map_id"]
    assert i8["points3d_kept"] == f16["points3d_kept"]
    assert i8["descriptor_bytes"] < 0.51 * f16["descriptor_bytes"]
    assert i8["map_bytes"] == (tmp_path / "int8" / "map.h5").stat().st_size < f16["map_bytes"]
    m8, m16 = load_map(tmp_path / "int8" / "map.h5"), load_map(tmp_path / "float16" / "map.h5")
    assert m8.descriptor_encoding == "int8" and m8.descriptors.dtype == np.float32
    # half an int8 step of the largest value (plus float16 rounding on the other side)
    err = np.abs(m8.descriptors - m16.descriptors.astype(np.float32))
    assert np.all(err <= np.abs(m16.descriptors).max(0).astype(np.float32) / 254 * 1.1 + 4e-3)
    with pytest.raises(PramError, match="unknown descriptor encoding"):
        build_landmark_map({"a": rec}, tmp_path / "features.h5", WorkDir(tmp_path / "bad"),
                           LandmarkConfig(descriptor_encoding="int4"), "synthetic")
    assert not (tmp_path / "bad" / "map.h5").exists()


def test_variance_share_in_blocks_equals_one_block(monkeypatch):
    import pram.landmarks.filter as filt
    rng = np.random.default_rng(12)
    xyz = rng.normal(size=(500, 3))
    whole = filt.variance_share(xyz, 20)
    monkeypatch.setattr(filt, "VARIANCE_BLOCK_POINTS", 33)
    assert np.allclose(filt.variance_share(xyz, 20), whole, rtol=0, atol=1e-12)
    assert whole.shape == (500,) and (whole >= 0).all() and (whole <= 1).all()


def _corridor(length=8.0, half_width=0.75, per_wall=800, seed=5):
    """Points on the two walls of a corridor along x (z up), seen by cameras on its centre line
    looking at one wall or the other; returns xyz, wall index per point, observations and centres."""
    rng = np.random.default_rng(seed)
    xyz = np.concatenate([np.column_stack([rng.uniform(0, length, per_wall), np.full(per_wall, sign * half_width),
                                           rng.uniform(0.0, 2.5, per_wall)]) for sign in (1, -1)])
    wall = np.repeat([0, 1], per_wall)
    centers = np.column_stack([np.linspace(0.5, length - 0.5, 16), np.zeros(16), np.full(16, 1.5)])
    obs_point, obs_image = [], []
    for i, c in enumerate(centers):
        ids = np.nonzero((wall == i % 2) & (np.abs(xyz[:, 0] - c[0]) < 2.0))[0]
        obs_point += ids.tolist()
        obs_image += [i] * len(ids)
    return xyz, wall, np.asarray(obs_point), np.asarray(obs_image), centers


def test_viewing_directions_point_away_from_the_cameras():
    xyz, wall, op, oi, centers = _corridor()
    up = np.array([0.0, 0.0, 1.0])
    d = viewing_directions(xyz, op, oi, centers, up)
    seen = np.bincount(op, minlength=len(xyz)) > 0
    assert seen.all()
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)
    across = np.array([0.0, 1.0, 0.0]) @ ground_basis(up).T  # +y in the ground plane's coordinates
    assert np.all(d[wall == 0] @ across > 0.3) and np.all(d[wall == 1] @ across < -0.3)
    assert np.all(viewing_directions(xyz, op[:0], oi[:0], centers, up) == 0)


def test_direction_weight_keeps_facing_walls_apart():
    xyz, wall, op, oi, centers = _corridor()
    up = np.array([0.0, 0.0, 1.0])
    plain = clustering_features(xyz, op, oi, centers, up, 0.0)
    assert np.array_equal(plain, project_to_ground(xyz, up))
    with_dir = clustering_features(xyz, op, oi, centers, up, 2.0)
    assert with_dir.shape == (len(xyz), 4)
    assert np.allclose(np.linalg.norm(with_dir[:, 2:], axis=1), 2.0)

    def walls_per_landmark(feat):
        labels = cluster_points(feat, 4, "birch")
        return sorted(len(np.unique(wall[labels == k])) for k in np.unique(labels))

    # on the ground plane alone the corridor is cut across: each landmark holds both walls
    assert walls_per_landmark(plain) == [2, 2, 2, 2]
    # with the viewing direction each landmark lies on one wall
    assert walls_per_landmark(with_dir) == [1, 1, 1, 1]


def test_build_with_viewing_directions(tmp_path):
    from pram.config import preset_config
    assert preset_config("building").landmarks.direction_weight > 0
    assert LandmarkConfig().direction_weight == 0  # the paper's clustering by default
    rng = np.random.default_rng(6)
    rec, feats = synthetic_scene(tmp_path, rng)
    write_features(tmp_path / "features.h5", feats)
    stats = build_landmark_map({"s": rec}, tmp_path / "features.h5", WorkDir(tmp_path / "w"),
                               LandmarkConfig(num_landmarks=4, direction_weight=2.0), "synthetic")
    assert stats["landmarks"] == 4
    assert load_map(tmp_path / "w" / "map.h5").num_landmarks == 4
