"""The hierarchical baseline: VLAD retrieval, lifting, exact localization of a synthetic scene, the run."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import h5py
import numpy as np
import pycolmap
import pytest

from pram import PramError
from pram.baseline.hierarchical import HierarchicalLocalizer, ReferenceImage, lift_matches, reference_images
from pram.baseline.run import run_baseline
from pram.config import BaselineConfig
from pram.datasets.layout import write_dataset
from pram.features.base import Features
from pram.features.io import write_features
from pram.features.sift import NearestNeighborMatcher
from pram.geometry import Camera, Pose, pose_error
from pram.retrieval import RetrievalIndex, build_retrieval_index, load_or_build_index, vlad
from pram.work import WorkDir, WorkInfo

W, H, F = 640, 480, 500.0
CAM = Camera("PINHOLE", W, H, np.array([F, F, W / 2, H / 2]))


def wall_pose(x: float, yaw_deg: float = 0.0, frame=np.eye(3)) -> Pose:
    """Camera at (x, -3, 1.5) of the scene looking at the wall y = 0 (+y), optionally turned about z;
    `frame` rotates the whole scene into the world (a second scene of a multi-scene map)."""
    a = np.radians(yaw_deg)
    fwd = np.array([np.sin(a), np.cos(a), 0.0])
    right = np.cross(fwd, [0, 0, 1.0])
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd]) @ frame.T
    c = frame @ np.array([x, -3.0, 1.5])
    return Pose(R, -R @ c)


def project(xyz, pose: Pose):
    pc = xyz @ pose.R.T + pose.t
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = pc[:, :2] / z[:, None] * F + np.array([W / 2, H / 2]) - 0.5  # OpenCV pixels
    vis = (z > 0.5) & (uv[:, 0] > 2) & (uv[:, 0] < W - 3) & (uv[:, 1] > 2) & (uv[:, 1] < H - 3)
    return uv, vis


class Scene:
    """A 30 m textured wall with depth relief, reference cameras along it; per-point descriptors."""

    def __init__(self, rng, prefix="", n_ref=14, dim=32, frame=np.eye(3), n_points=3000, n_distract=150):
        self.rng, self.prefix, self.dim, self.frame = rng, prefix, dim, frame
        local = np.stack([rng.uniform(0, 30, n_points), rng.uniform(-0.4, 0.4, n_points),
                          rng.uniform(0, 3, n_points)], 1)
        self.xyz = local @ frame.T
        # each 3 m of wall has its own "texture" (3 descriptor clusters), every point its own detail:
        # the clusters make VLAD retrieval meaningful, the detail makes nearest-neighbour matching work
        texture = rng.normal(size=(10, 3, dim))
        d = texture[np.minimum(local[:, 0] // 3, 9).astype(int), rng.integers(0, 3, n_points)]
        d = (d + 0.6 * rng.normal(size=(n_points, dim))).astype(np.float32)
        self.desc = d / np.linalg.norm(d, axis=1, keepdims=True)
        self.n_distract = n_distract
        self.names = [f"{prefix}ref{i:02d}.png" for i in range(n_ref)]
        self.poses = {n: wall_pose(2.0 + 2.0 * i, frame=frame) for i, n in enumerate(self.names)}
        self.features: dict[str, Features] = {}
        self.rec = pycolmap.Reconstruction()
        self.rec.add_camera_with_trivial_rig(CAM.to_pycolmap(1))
        obs: dict[int, list] = {}
        for k, n in enumerate(self.names):
            kp, desc, pid = self.observe(self.poses[n], noise=0.05)
            self.features[n] = Features(kp, np.ones(len(kp), np.float32), desc, (W, H))
            p = self.poses[n]
            image = pycolmap.Image(name=n, keypoints=(kp + 0.5).astype(np.float64), camera_id=1, image_id=k + 1)
            self.rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(p.R), p.t))
            for i, j in enumerate(pid):
                if j >= 0:
                    obs.setdefault(int(j), []).append((k + 1, i))
        for j, el in obs.items():
            track = pycolmap.Track()
            for iid, i in el:
                track.add_element(iid, i)
            self.rec.add_point3D(self.xyz[j], track)

    def observe(self, pose: Pose, noise: float = 0.0):
        """Keypoints = exact projections of the visible points (+ distractors without a 3D point),
        descriptors = the point's (+ noise), random for distractors. pid -1 for distractors."""
        uv, vis = project(self.xyz, pose)
        idx = np.nonzero(vis)[0]
        kp = np.vstack([uv[idx], self.rng.uniform([0, 0], [W - 1, H - 1], (self.n_distract, 2))]).astype(np.float32)
        d = np.vstack([self.desc[idx] + self.rng.normal(0, noise, (len(idx), self.dim)),
                       self.rng.normal(size=(self.n_distract, self.dim))]).astype(np.float32)
        pid = np.concatenate([idx, -np.ones(self.n_distract, np.int64)])
        perm = self.rng.permutation(len(kp))
        return kp[perm], d[perm], pid[perm]

    def query(self, pose: Pose) -> Features:
        kp, desc, _ = self.observe(pose, noise=0.0)
        return Features(kp, np.ones(len(kp), np.float32), desc, (W, H))


def write_map(work: Path, scenes: list[Scene], feature_name: str = "sift", datasets: list[str] | None = None):
    """features.h5 + sfm (+ sfm/<scene> for several) + datasets.json, as pram.mapping writes them."""
    work.mkdir(parents=True, exist_ok=True)
    with h5py.File(work / "features.h5", "w") as f:
        f.attrs["features"] = feature_name
        f.attrs["descriptor_dim"] = scenes[0].dim
        for s in scenes:
            for n, feats in s.features.items():
                write_features(f, n, feats)
    names = [s.prefix.rstrip("/") or "scene" for s in scenes]
    for s, name in zip(scenes, names):
        d = work / "sfm" if len(scenes) == 1 else work / "sfm" / name
        d.mkdir(parents=True, exist_ok=True)
        s.rec.write(str(d))
    WorkDir(work).save_info(WorkInfo(datasets=datasets or [str(work / n) for n in names], scenes=names,
                                     features=feature_name, matcher="nn", config={}))


def localizer_for(work: Path, k: int = 5) -> HierarchicalLocalizer:
    refs = reference_images(WorkDir(work).load_scene_models(), work / "features.h5")
    cfg = BaselineConfig(num_retrieved=k, vocabulary_size=16)
    index = build_retrieval_index(work / "features.h5", list(refs), cfg)
    return HierarchicalLocalizer(index, refs, None, NearestNeighborMatcher(ratio_test=0.9), cfg)


# ---------------------------------------------------------------------------------------------
# retrieval


def test_vlad_is_normalised_and_order_free():
    rng = np.random.default_rng(0)
    c = rng.normal(size=(8, 16)).astype(np.float32)
    x = rng.normal(size=(300, 16)).astype(np.float32)
    v = vlad(x, c)
    assert v.shape == (8 * 16,) and np.isclose(np.linalg.norm(v), 1.0)
    assert np.allclose(vlad(x[rng.permutation(300)], c), v, atol=1e-6)
    assert not np.any(vlad(np.zeros((0, 16), np.float32), c))


def test_retrieval_finds_the_image_with_its_own_clusters(tmp_path):
    """Synthetic descriptors: each reference image draws from three clusters of its own plus a shared
    background; a new draw from image j's clusters must retrieve image j first."""
    rng = np.random.default_rng(1)
    dim, n_img = 32, 12
    own = rng.normal(size=(n_img, 3, dim)) * 3
    background = rng.normal(size=(4, dim)) * 3

    def draw(j, n=400):
        centres = np.vstack([own[j], background])[rng.integers(0, 7, n)]
        return (centres + rng.normal(0, 0.3, (n, dim))).astype(np.float32)

    with h5py.File(tmp_path / "features.h5", "w") as f:
        for j in range(n_img):
            d = draw(j)
            write_features(f, f"img{j:02d}", Features(rng.uniform(0, 100, (len(d), 2)).astype(np.float32),
                                                      np.ones(len(d), np.float32), d, (100, 100)))
    names = [f"img{j:02d}" for j in range(n_img)]
    # fewer words than clusters, as in real data: a word's residual then points to the clusters present
    cfg = BaselineConfig(vocabulary_size=8)
    idx = build_retrieval_index(tmp_path / "features.h5", names, cfg)
    assert idx.descriptors.shape == (n_img, 8 * dim)
    for j in range(n_img):
        top = idx.query(draw(j, 300), 3)
        assert top[0][0] == names[j], (j, top)
        assert top[0][1] > top[1][1]
    # saved at half precision, loaded back, reused while the images and settings are the same
    p = tmp_path / "retrieval.h5"
    idx2 = load_or_build_index(p, tmp_path / "features.h5", names, cfg)
    assert p.is_file() and idx2.signature == idx.signature
    loaded = RetrievalIndex.load(p)
    assert loaded.names == names and [n for n, _ in loaded.query(draw(4), 1)] == ["img04"]
    idx3 = load_or_build_index(p, tmp_path / "features.h5", names[:-1], cfg)  # other images: rebuilt
    assert len(idx3) == n_img - 1
    with pytest.raises(PramError, match="dimension"):
        idx.query(np.zeros((5, dim + 1), np.float32), 1)


def test_top_k_pairs_in_chunks_match_the_full_similarity_matrix():
    rng = np.random.default_rng(2)
    g = rng.normal(size=(37, 24)).astype(np.float32)
    g[5] = g[9]  # equal similarities: ties broken by index
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    idx = RetrievalIndex([f"i{j}" for j in range(37)], np.zeros((1, 24), np.float32), g)
    sim = (g.astype(np.float64) @ g.T.astype(np.float64)).astype(np.float32)  # equal rows tie exactly
    assert sim[14, 5] == sim[14, 9]
    np.fill_diagonal(sim, -np.inf)
    for k in (1, 4, 36, 50):
        dense = [(i, int(j)) for i in range(37) for j in np.argsort(-sim[i], kind="stable")[:min(k, 36)]]
        assert idx.top_k_pairs(k, rows_per_chunk=5) == dense
        assert idx.top_k_pairs(k) == dense


def test_top_k_between_searches_only_the_given_columns():
    rng = np.random.default_rng(3)
    g = rng.normal(size=(30, 16)).astype(np.float32)
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    idx = RetrievalIndex([f"i{j}" for j in range(30)], np.zeros((1, 16), np.float32), g)
    rows, columns = [3, 20, 25, 29], list(range(10, 26))  # rows 20 and 25 lie among the columns
    sim = (g.astype(np.float64) @ g.T.astype(np.float64)).astype(np.float32)
    for k in (1, 5, 16):
        dense = []
        for i in rows:
            cols = [j for j in columns if j != i]
            dense += [(i, cols[j]) for j in np.argsort(-sim[i, cols], kind="stable")[:k]]
        assert idx.top_k_between(rows, columns, k, rows_per_chunk=3) == dense
    assert idx.top_k_between(rows, [], 3) == [] and idx.top_k_between([5], [5], 3) == []


def test_top_k_pairs_holds_a_bounded_block_of_similarities_whatever_n():
    import tracemalloc

    import pram.retrieval as retrieval
    n, dim = 4000, 8
    rng = np.random.default_rng(5)
    g = rng.normal(size=(n, dim)).astype(np.float32)
    idx = RetrievalIndex([f"i{j}" for j in range(n)], np.zeros((1, dim), np.float32), g)
    bound = retrieval.TOP_K_CHUNK_ENTRIES * 4
    tracemalloc.start()
    try:
        pairs = idx.top_k_pairs(2)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    # the (chunk, N) float32 block and the output list: far below one N x N matrix (64 MB) or 1024 rows
    assert len(pairs) == 2 * n and peak < bound + 3 * 2**20 < 4 * n * n // 2
    sim = g[:50] @ g.T
    sim[np.arange(50), np.arange(50)] = -np.inf
    assert [j for i, j in pairs[:100]] == [int(j) for row in np.argsort(-sim, kind="stable")[:, :2] for j in row]


def test_retrieval_of_a_map_image_returns_itself_synthetic_scene(tmp_path):
    s = Scene(np.random.default_rng(2))
    write_map(tmp_path, [s])
    loc = localizer_for(tmp_path)
    first = 0
    for n in s.names:
        own = loc.retrieve(s.features[n], 2)  # the map image's own features
        assert own[0][0] == n and own[0][1] > 0.999 and own[1][1] < 0.9
        top = [m for m, _ in loc.retrieve(s.query(s.poses[n]), 2)]  # a new view from the same pose
        assert n in top
        first += top[0] == n
    assert first >= len(s.names) - 2


@pytest.mark.slow
def test_retrieval_real_7scenes_adjacent_frame(shared_data, tmp_path):
    """Real kitchen (XFeat): a video frame two frames after a mapping frame (not itself in the map)
    retrieves that mapping frame first among the mapping images."""
    from pram.config import FeatureConfig
    from pram.datasets.layout import load_dataset
    from pram.features import get_extractor
    from pram.io_utils import read_image
    root = shared_data("7scenes-redkitchen-a")
    ds = load_dataset(root)
    frames = sorted(p.name for p in (root / "images").iterdir())
    mapping = sorted(ds.mapping)[::3]  # every third mapping image keeps the test short
    ext = get_extractor(FeatureConfig(name="xfeat"))
    path = tmp_path / "features.h5"
    with h5py.File(path, "w") as f:
        for n in mapping:
            write_features(f, n, ext.extract(ds.read_image(n)))
    idx = build_retrieval_index(path, mapping, BaselineConfig())
    probes = [n for n in mapping[::3] if frames.index(n) + 2 < len(frames)]
    hits = 0
    for n in probes:
        nxt = frames[frames.index(n) + 2]
        assert nxt not in mapping
        top = idx.query(ext.extract(read_image(root / "images" / nxt)).descriptors, 1)[0][0]
        hits += top == n
    assert hits >= len(probes) - 1, f"{hits} of {len(probes)}"


# ---------------------------------------------------------------------------------------------
# lifting and pose


def test_lift_keeps_one_point_per_query_keypoint():
    feats = Features(np.zeros((4, 2), np.float32), np.ones(4, np.float32), np.zeros((4, 2), np.float32), (10, 10))
    a = ReferenceImage("a", "s", feats, np.array([10, 11, -1, 12]), np.arange(12.0).reshape(4, 3))
    b = ReferenceImage("b", "s", feats, np.array([11, 10, 13, -1]), np.arange(12.0).reshape(4, 3) + 100)
    # query kp 0 -> a:0 (pt 10, 0.9) and b:1 (pt 10, 0.8): one pair with votes 1.7
    # query kp 1 -> a:1 (pt 11, 0.5) and b:2 (pt 13, 0.9): pt 13 wins
    # query kp 2 -> a:2 (no 3D point): dropped
    lifted = lift_matches([(a, np.array([[0, 0], [1, 1], [2, 2]]), np.array([0.9, 0.5, 0.9])),
                           (b, np.array([[0, 1], [1, 2]]), np.array([0.8, 0.9]))])
    lm = lifted["s"]
    assert lm.num_raw == 4
    assert lm.query_idx.tolist() == [0, 1] and lm.point3D_ids.tolist() == [10, 13]
    assert np.allclose(lm.votes, [1.7, 0.9])
    assert np.allclose(lm.xyz[1], b.xyz[2])


def test_hierarchical_localizes_synthetic_scene_exactly(tmp_path):
    rng = np.random.default_rng(3)
    s = Scene(rng)
    write_map(tmp_path, [s])
    loc = localizer_for(tmp_path, k=5)
    for x, yaw in ((7.3, 0.0), (15.9, 12.0), (24.2, -8.0)):
        gt = wall_pose(x, yaw)
        r = loc.localize_features(s.query(gt), CAM)
        assert r.success, r.reason
        dt, dr = pose_error(r.R, r.t, gt.R, gt.t)
        assert dt < 1e-4 and dr < 1e-3, (x, dt, dr)
        assert len(r.retrieved) == 5 and r.num_inliers >= 0.95 * r.num_matches > 100
        assert set(r.timings_ms) >= {"features", "retrieval", "recognition", "matching", "pose", "refinement",
                                     "total"}
        assert r.timings_ms["total"] >= r.timings_ms["matching"] > 0
        assert r.qvec is not None and r.to_dict()["retrieved"] == r.retrieved


def test_multi_scene_map_picks_the_right_scene(tmp_path):
    rng = np.random.default_rng(4)
    frame_b = cv2.Rodrigues(np.array([0.3, -0.2, 1.1]))[0]
    a, b = Scene(rng, prefix="a/", n_ref=8), Scene(rng, prefix="b/", n_ref=8, frame=frame_b)
    write_map(tmp_path, [a, b])
    loc = localizer_for(tmp_path, k=6)
    assert len(loc.references) == 16
    gt = wall_pose(9.1, 5.0, frame=frame_b)
    r = loc.localize_features(b.query(gt), CAM)
    assert r.success and r.scene == "b"
    dt, dr = pose_error(r.R, r.t, gt.R, gt.t)
    assert dt < 1e-4 and dr < 1e-3


def test_bad_queries_give_a_reason_not_a_crash(tmp_path):
    rng = np.random.default_rng(5)
    s = Scene(rng, n_ref=6)
    write_map(tmp_path, [s])
    loc = localizer_for(tmp_path)
    empty = Features(np.zeros((0, 2), np.float32), np.zeros(0, np.float32), np.zeros((0, 32), np.float32), (W, H))
    r = loc.localize_features(empty, CAM)
    assert not r.success and r.reason == "no keypoints"
    noise = Features(rng.uniform(0, 400, (300, 2)).astype(np.float32), np.ones(300, np.float32),
                     rng.normal(size=(300, 32)).astype(np.float32), (W, H))
    r = loc.localize_features(noise, CAM)
    assert not r.success and r.reason and r.R is None
    with pytest.raises(PramError, match="intrinsics"):
        loc.localize_features(s.query(s.poses[s.names[0]]), Camera("PINHOLE", 320, 240, CAM.params))


def test_from_work_builds_then_reuses_the_index_and_counts_map_bytes(tmp_path):
    s = Scene(np.random.default_rng(6), n_ref=6)
    write_map(tmp_path, [s])  # "sift" features: the SIFT extractor and the NN matcher are cheap to make
    loc = HierarchicalLocalizer.from_work(tmp_path)
    assert (tmp_path / "retrieval.h5").is_file()
    mtime = (tmp_path / "retrieval.h5").stat().st_mtime_ns
    loc2 = HierarchicalLocalizer.from_work(tmp_path)
    assert (tmp_path / "retrieval.h5").stat().st_mtime_ns == mtime
    assert np.allclose(loc2.index.descriptors, loc.index.descriptors)
    mb = loc.map_bytes()
    n_kp = sum(len(f) for f in s.features.values())
    n_obs = sum(p.track.length() for p in s.rec.points3D.values())
    K, D = loc.index.centers.shape
    assert mb["keypoints"] == n_kp * 8 and mb["local_descriptors"] == n_kp * 32 * 2
    assert mb["points3d"] == len(s.rec.points3D) * 24 and mb["tracks"] == n_obs * 8
    assert mb["global_descriptors"] == 6 * K * D * 2 and mb["vocabulary"] == K * D * 4
    assert mb["total"] == sum(mb[k] for k in ("keypoints", "local_descriptors", "global_descriptors",
                                              "vocabulary", "points3d", "tracks"))


# ---------------------------------------------------------------------------------------------
# the run end to end


class CodedImageExtractor:
    """Stands in for a real extractor: images are flat colours whose value names a precomputed view."""
    name = "sift"
    descriptor_dim = 32

    def __init__(self, views: dict[int, Features]):
        self.views = views

    def extract(self, image):
        return self.views[int(image[0, 0, 0])]


def test_run_baseline_end_to_end_synthetic(tmp_path, monkeypatch):
    rng = np.random.default_rng(7)
    s = Scene(rng, n_ref=8)
    root = tmp_path / "ds"
    queries = {f"q{i}.png": wall_pose(x, yaw) for i, (x, yaw) in enumerate([(5.5, 3.0), (9.2, -6.0), (13.7, 0.0)])}
    views = {}
    (root / "images").mkdir(parents=True)
    for i, (n, p) in enumerate([*s.poses.items(), *queries.items()]):
        cv2.imwrite(str(root / "images" / n), np.full((H, W, 3), 10 + i, np.uint8))
        views[10 + i] = s.query(p)
    write_dataset(root, {n: CAM for n in [*s.names, *queries]}, {**s.poses, **queries}, s.names, list(queries))
    work = tmp_path / "work"
    write_map(work, [s], datasets=[str(root.resolve())])
    import pram.features
    import pram.mapping.build  # noqa: F401  (imported before the patch, so it keeps the real registry)
    monkeypatch.setattr(pram.features, "get_extractor", lambda cfg, device=None: CodedImageExtractor(views))
    m = run_baseline([root], work)
    assert m["method"] == "hierarchical" and m["num_queries"] == 3 and m["num_localized"] == 3
    assert m["recall"]["0.05m_5deg"] == 1.0 and m["median_translation_m"] < 1e-4
    assert m["recognition_precision_at_1"] is None
    assert m["map_bytes"] == m["map_bytes_parts"]["total"] > 0
    assert set(m["timing_ms"]) >= {"features", "recognition", "retrieval", "matching", "pose", "refinement", "total"}
    assert m["timing_ms"]["recognition"] == m["timing_ms"]["retrieval"]
    lines = (work / "poses_hierarchical.txt").read_text().split("\n")
    assert sorted(ln.split()[0] for ln in lines if ln) == sorted(queries)
    assert json.loads((work / "metrics_hierarchical.json").read_text())["num_localized"] == 3


@pytest.mark.slow
def test_run_baseline_real_fountain(shared_data, tmp_path):
    """Real strecha-fountain-p11: map (XFeat + LighterGlue) then HM on its 4 queries."""
    root = shared_data("strecha-fountain-p11")
    m = run_baseline([root], tmp_path / "w")
    assert m["num_queries"] == 4 and m["method"] == "hierarchical"
    assert m["num_localized"] >= 3 and m["recall"]["0.5m_5deg"] >= 0.75, m
    assert (tmp_path / "w" / "retrieval.h5").is_file() and (tmp_path / "w" / "poses_hierarchical.txt").is_file()
    again = run_baseline([root], tmp_path / "w")  # reuses the map
    assert again["map_build_s"] == 0.0 and again["num_queries"] == 4
