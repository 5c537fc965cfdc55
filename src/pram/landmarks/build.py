"""Reference models + features.h5 -> the landmark map (paper Sec. 3.1-3.2).

Writes WORK/map.h5, WORK/point_labels.h5, WORK/map_stats.json, WORK/landmarks.html and
WORK/landmarks_topdown.png. Each scene is filtered, projected to its own ground plane and clustered on
its own; labels are then made globally unique (1..L in scene order).
"""
from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import pycolmap
from tqdm import tqdm

from .. import PramError
from ..config import LandmarkConfig
from ..geometry import rotmat_to_qvec
from ..io_utils import atomic_path, write_json
from ..mapfile import (VRF_PARAMS, LandmarkMap, compute_landmarks_id, encode_map_descriptors, hierarchical_map_bytes,
                       map_file_bytes, save_map)
from ..quantization import check_encoding
from .cluster import choose_num_landmarks, cluster_points, image_support
from .covisibility import covisibility
from .descriptors import point_descriptors, reduce_dimension
from .filter import keep_mask
from .ground import clustering_features, estimate_up
from .prune import make_projector, prune_landmark_to_coverage, radius_steps
from .vrf import image_order, landmark_image_counts, select_vrfs, vrf_coverage
from ..work import WorkDir

logger = logging.getLogger("pram")


@dataclass
class SceneData:
    """A pycolmap model as flat arrays. Observations are (point index, image index, keypoint index)."""
    image_names: list[str]
    cameras: list[pycolmap.Camera]
    R: np.ndarray  # (I, 3, 3) world->camera
    t: np.ndarray  # (I, 3)
    point_ids: np.ndarray  # (P,) int64
    xyz: np.ndarray  # (P, 3)
    obs_point: np.ndarray  # (O,) int64
    obs_image: np.ndarray  # (O,) int64
    obs_keypoint: np.ndarray  # (O,) int64

    @property
    def centers(self) -> np.ndarray:
        return -np.einsum("nji,nj->ni", self.R, self.t)


def scene_arrays(rec: pycolmap.Reconstruction) -> SceneData:
    image_ids = sorted(rec.reg_image_ids())
    index = {iid: i for i, iid in enumerate(image_ids)}
    names, cams, Rs, ts = [], [], [], []
    for iid in image_ids:
        im = rec.image(iid)
        pose = im.cam_from_world()
        names.append(im.name)
        cams.append(rec.camera(im.camera_id))
        Rs.append(np.asarray(pose.rotation.matrix()))
        ts.append(np.asarray(pose.translation))
    pids, xyz, op, oi, ok = [], [], [], [], []
    for n, (pid, p) in enumerate(rec.points3D.items()):
        pids.append(pid)
        xyz.append(p.xyz)
        for el in p.track.elements:
            if el.image_id in index:
                op.append(n)
                oi.append(index[el.image_id])
                ok.append(el.point2D_idx)
    as_int = lambda v: np.asarray(v, dtype=np.int64)  # noqa: E731
    return SceneData(names, cams, np.asarray(Rs).reshape(-1, 3, 3), np.asarray(ts).reshape(-1, 3), as_int(pids),
                     np.asarray(xyz, dtype=np.float64).reshape(-1, 3), as_int(op), as_int(oi), as_int(ok))


def _feature_group(ff: h5py.File, name: str, scene: str) -> h5py.Group:
    for n in (name, f"{scene}/{name}"):
        if n in ff and "descriptors" in ff[n]:
            return ff[n]
    raise PramError(f"no features for image {name} (scene {scene}) in {ff.filename}")


def prune_radius(cfg: LandmarkConfig, cameras, px: float | None = None) -> float:
    """A pruning radius (default lambda_o = prune_radius_px) in pixels for this scene's images (see
    LandmarkConfig.prune_reference_diagonal_px)."""
    px = cfg.prune_radius_px if px is None else px
    if not cfg.prune_reference_diagonal_px:
        return px
    diag = float(np.median([np.hypot(c.width, c.height) for c in cameras]))
    return px * diag / cfg.prune_reference_diagonal_px


def _medoid_descriptors(ff: h5py.File, scene: str, sd: SceneData, points: np.ndarray) -> np.ndarray:
    """Medoid descriptor of each of `points` (indices into sd) from the features.h5 observations."""
    sel = np.isin(sd.obs_point, points)
    op, oi, ok = sd.obs_point[sel], sd.obs_image[sel], sd.obs_keypoint[sel]
    order = np.lexsort((oi, op))
    op, oi, ok = op[order], oi[order], ok[order]
    desc = None
    for i in np.unique(oi):
        m = oi == i
        d = _feature_group(ff, sd.image_names[i], scene)["descriptors"][()]  # (D, N)
        if ok[m].max() >= d.shape[1]:
            raise PramError(f"{sd.image_names[i]}: the model refers to keypoint {ok[m].max()} but features.h5 "
                            f"holds {d.shape[1]}; the model and features.h5 do not belong together")
        if desc is None:
            desc = np.empty((len(op), d.shape[0]), dtype=np.float32)
        desc[m] = d[:, ok[m]].T
    pos = np.searchsorted(points, op)  # points is sorted
    offsets = np.concatenate([[0], np.cumsum(np.bincount(pos, minlength=len(points)))])
    return point_descriptors(desc, offsets)


def _vrf_fields(cam: pycolmap.Camera, R: np.ndarray, t: np.ndarray) -> tuple:
    params = np.zeros(VRF_PARAMS)
    p = np.asarray(cam.params, dtype=np.float64)
    params[:len(p)] = p
    return cam.model.name, (cam.width, cam.height), params, rotmat_to_qvec(R), np.asarray(t, np.float64)


@dataclass
class PruningReuse:
    """What a map update keeps of the pruning of landmarks it did not change."""
    kept: np.ndarray  # (F,) bool: the `kept` flag of each filtered point (used where `prune` is False)
    radii: np.ndarray  # (K,) pruning radius of each landmark (px; NaN where unknown)
    prune: np.ndarray  # (K,) bool: the landmarks pruned again


@dataclass
class SceneLandmarks:
    """One scene's landmarks as built by build_scene. Labels are 0..K-1 here; `offset` makes them the
    map's global labels (offset + 1 .. offset + K)."""
    scene: str
    sd: SceneData
    up: np.ndarray  # (3,) the scene's up direction
    up_method: str
    labels: np.ndarray  # (F,) landmark of each filtered point
    fidx: np.ndarray  # (F,) filtered points, indices into sd
    kept: np.ndarray  # (F,) bool, kept by the pruning
    kidx: np.ndarray  # (M,) kept points, indices into sd (sorted)
    stored: np.ndarray  # (F,) bool, in map.h5: `kept`, or every point with keep_pruned_for_refinement
    desc: np.ndarray  # (S, D) descriptors of the stored points
    vrf: np.ndarray  # (K,) VRF of each landmark, index into sd's images
    vrf_fields: list[tuple]  # (model, size, params, qvec, tvec) of each VRF
    counts: np.ndarray  # (I, K) filtered points of each landmark each image observes
    num_landmarks: int
    requested: int  # landmarks asked for (fewer may form)
    trials: list[dict]  # `--landmarks auto`: one record per landmark count tried
    radii_used: np.ndarray  # (K,) pruning radius of each landmark (px)
    cov_f: np.ndarray  # (K,) share of the filtered points the VRF observes
    cov_k: np.ndarray  # (K,) ... of the kept points
    in_view_k: np.ndarray  # (K,) share of the kept points inside the VRF's view
    support_k: np.ndarray  # (I,) most kept points of a single landmark each image observes
    n_obs: int  # observations in the reference model
    distance_outliers: int = 0  # points the filter's distance rule dropped (filter.keep_mask)
    offset: int = 0
    # (K,) the map's label of each of the scene's landmarks; None: offset + 1 .. offset + K
    landmark_ids: np.ndarray | None = None
    # seconds of each step (model arrays, filter, landmarks, pruning, descriptors, coverage)
    timings_s: dict = dataclasses.field(default_factory=dict)

    @property
    def global_ids(self) -> np.ndarray:
        """(K,) the map's label of each landmark of the scene."""
        if self.landmark_ids is not None:
            return np.asarray(self.landmark_ids, np.int64)
        return self.offset + 1 + np.arange(self.num_landmarks, dtype=np.int64)

    @property
    def point_global_labels(self) -> np.ndarray:
        """(F,) the map's label of each filtered point."""
        return self.global_ids[self.labels]


def build_scene(scene: str, rec: pycolmap.Reconstruction, ff: h5py.File, cfg: LandmarkConfig) -> SceneLandmarks:
    """Filter, cluster, choose VRFs, prune and describe one scene. Labels here are 0..K-1."""
    clock = _Clock()
    sd = scene_arrays(rec)
    clock.lap("model_arrays")
    P, I = len(sd.xyz), len(sd.image_names)
    if P == 0 or I == 0:
        raise PramError(f"scene {scene}: the reference model has no 3D points or no registered images")
    keep_f, far = keep_mask(sd.xyz, cfg)
    fidx = np.nonzero(keep_f)[0]
    if len(fidx) == 0:
        raise PramError(f"scene {scene}: the covariance filter removed every 3D point")
    f_obs_point, f_obs_image = filtered_observations(sd, fidx)
    clock.lap("filter")

    up, up_method = estimate_up(sd.R, sd.centers)
    xy = clustering_features(sd.xyz[fidx], f_obs_point, f_obs_image, sd.centers, up, cfg.direction_weight)
    trials: list[dict] = []
    if isinstance(cfg.num_landmarks, str):
        if cfg.num_landmarks != "auto":
            raise PramError(f"--landmarks must be a number or 'auto', got {cfg.num_landmarks!r}")
        n_req, labels, trials = choose_num_landmarks(xy, f_obs_point, f_obs_image, I, cfg)
    else:
        n_req = int(cfg.num_landmarks)
        labels = cluster_points(xy, n_req, cfg.clustering, cfg.birch_threshold, cfg.seed, cfg.birch_weighted)
    K = int(labels.max()) + 1
    if K < n_req:
        logger.warning("scene %s: %d landmarks requested, %d formed", scene, n_req, K)
    clock.lap("landmarks")
    out = describe_scene(scene, sd, fidx, labels, ff, cfg, up, up_method, n_req, trials)
    out.distance_outliers = far
    out.timings_s = {**clock.laps, **out.timings_s}
    return out


class _Clock:
    """Seconds between laps, by name."""

    def __init__(self) -> None:
        self.laps: dict[str, float] = {}
        self._t = time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.laps[name] = self.laps.get(name, 0.0) + now - self._t
        self._t = now


def filtered_observations(sd: SceneData, fidx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The observations of the points fidx (sorted indices into sd): (index into fidx, image index)."""
    remap = np.full(len(sd.xyz), -1, np.int64)
    remap[fidx] = np.arange(len(fidx))
    osel = remap[sd.obs_point] >= 0
    return remap[sd.obs_point[osel]], sd.obs_image[osel]


def describe_scene(scene: str, sd: SceneData, fidx: np.ndarray, labels: np.ndarray, ff: h5py.File,
                   cfg: LandmarkConfig, up: np.ndarray, up_method: str, requested: int, trials: list[dict],
                   reuse: PruningReuse | None = None) -> SceneLandmarks:
    """VRFs, pruning, descriptors and coverage of one scene's landmarks: the points fidx (sorted indices
    into sd) with their labels 0..K-1. reuse (a map update): only its `prune` landmarks are pruned
    again, the others keep their points' `kept` flags and their radii."""
    clock = _Clock()
    I = len(sd.image_names)
    f_obs_point, f_obs_image = filtered_observations(sd, fidx)
    K = int(labels.max()) + 1
    counts = landmark_image_counts(labels, f_obs_point, f_obs_image, K, I)
    orders = image_order(counts)
    vrf = select_vrfs(counts)

    todo = np.ones(K, bool) if reuse is None else np.asarray(reuse.prune, bool)
    kept = np.ones(len(fidx), dtype=bool) if reuse is None else np.asarray(reuse.kept, bool).copy()
    radii_used = np.zeros(K) if reuse is None else np.asarray(reuse.radii, np.float64).copy()
    if cfg.prune:
        projectors = [make_projector(c, R, t) for c, R, t in zip(sd.cameras, sd.R, sd.t)]
        radius = prune_radius(cfg, sd.cameras)
        radii = [radius]
        if cfg.prune_min_vrf_coverage > 0 and radius > 0:
            radii = radius_steps(radius, prune_radius(cfg, sd.cameras, cfg.prune_max_radius_px))
        lab_of_obs = labels[f_obs_point]
        for lab in tqdm(np.nonzero(todo)[0], desc=f"pruning {scene}", unit="landmark", leave=False):
            pts = np.nonzero(labels == lab)[0]
            local = np.full(len(fidx), -1, np.int64)
            local[pts] = np.arange(len(pts))
            m = lab_of_obs == lab
            op, oi = f_obs_point[m], f_obs_image[m]
            image_points = [np.unique(local[op[oi == i]]) for i in orders[lab]]
            keep_local, radii_used[lab] = prune_landmark_to_coverage(
                sd.xyz[fidx[pts]], image_points, [projectors[i] for i in orders[lab]], radii,
                cfg.prune_min_vrf_coverage)
            kept[pts] = keep_local
    clock.lap("pruning")  # with the VRFs

    kidx = fidx[kept]  # sorted indices into sd
    # the points the map stores: the kept ones, or every filtered one with `kept` as its VRF flag
    stored = np.ones_like(kept) if cfg.keep_pruned_for_refinement else kept
    desc = _medoid_descriptors(ff, scene, sd, fidx[stored])
    desc = reduce_dimension(desc, cfg.descriptor_dim)
    clock.lap("descriptors")

    # VRF coverage: share of the landmark's points its VRF observes (filtered and kept points)
    ksel = np.isin(sd.obs_point, kidx)
    k_obs_point, k_obs_image = np.searchsorted(kidx, sd.obs_point[ksel]), sd.obs_image[ksel]
    kept_counts = landmark_image_counts(labels[kept], k_obs_point, k_obs_image, K, I)
    cov_f = vrf_coverage(labels, counts, vrf)
    cov_k = vrf_coverage(labels[kept], kept_counts, vrf)
    support_k = image_support(labels[kept], k_obs_point, k_obs_image, I)
    # in view: share of the kept points that project into the VRF (in front, inside the image), i.e.
    # what landmark-wise matching can use, whether or not the VRF image itself detected them
    in_view_k = np.zeros(K)
    for lab in range(K):
        pts = kidx[labels[kept] == lab]
        if len(pts) and vrf[lab] >= 0:
            v = vrf[lab]
            in_view_k[lab] = make_projector(sd.cameras[v], sd.R[v], sd.t[v])(sd.xyz[pts])[1].mean()

    vrf_f = [_vrf_fields(sd.cameras[v], sd.R[v], sd.t[v]) for v in vrf]
    clock.lap("coverage")
    return SceneLandmarks(
        scene=scene, sd=sd, up=up, up_method=up_method, labels=labels, fidx=fidx, kept=kept, kidx=kidx,
        stored=stored, desc=desc, vrf=vrf, vrf_fields=vrf_f, counts=counts, num_landmarks=K, requested=requested,
        trials=trials,
        radii_used=radii_used, cov_f=cov_f, cov_k=cov_k, in_view_k=in_view_k, support_k=support_k,
        n_obs=len(sd.obs_point), timings_s=clock.laps)


def build_landmark_map(models: dict[str, pycolmap.Reconstruction], features_path: Path, work: WorkDir,
                       cfg: LandmarkConfig, feature_name: str) -> dict:
    """Build the landmark map of one or more scenes and write WORK/map.h5, point_labels.h5,
    map_stats.json, landmarks.html and landmarks_topdown.png. Returns the statistics."""
    if not models:
        raise PramError("no reference model to build a landmark map from")
    check_encoding(cfg.descriptor_encoding)
    features_path = Path(features_path)
    if not features_path.is_file():
        raise PramError(f"features file not found: {features_path}")
    t0 = time.perf_counter()
    scenes = list(models)
    results = []
    with h5py.File(features_path, "r") as ff:
        full_dim = int(ff.attrs.get("descriptor_dim", 0))
        for scene in scenes:
            results.append(build_scene(scene, models[scene], ff, cfg))
            r = results[-1]
            logger.info("scene %s: %d points reconstructed, %d filtered, %d kept, %d stored, %d landmarks (up: %s)",
                        scene, len(r.sd.xyz), len(r.fidx), len(r.kidx), int(np.count_nonzero(r.stored)),
                        r.num_landmarks, r.up_method)
        # a hierarchical map keeps every keypoint of a reference image, not only those with a 3D point
        all_keypoints = sum(int(_feature_group(ff, n, scene)["keypoints"].shape[0])
                            for scene, r in zip(scenes, results) for n in r.sd.image_names)

    # globally unique labels 1..L in scene order
    offset = 0
    for r in results:
        r.offset = offset
        offset += r.num_landmarks
    return write_landmark_map(results, work, cfg, feature_name, full_dim, all_keypoints, t0)


# the fields of a landmark no point belongs to any more (a map update removed its images): never a
# candidate (the localizer masks its recognizer class), its label never given again
_RETIRED_VRF = ("SIMPLE_PINHOLE", (1, 1), np.r_[1.0, 0.5, 0.5, np.zeros(VRF_PARAMS - 3)],
                np.array([1.0, 0, 0, 0]), np.zeros(3))


def write_landmark_map(results: list[SceneLandmarks], work: WorkDir, cfg: LandmarkConfig, feature_name: str,
                       full_dim: int, num_keypoints: int, t0: float | None = None,
                       retired: dict[int, str] | None = None, revision: int = 0) -> dict:
    """The map of the scenes' landmarks (labels: SceneLandmarks.global_ids) and WORK/map.h5,
    point_labels.h5, map_stats.json and the pictures. retired: label -> scene of the landmarks that
    keep their label but no longer have points (a map update); revision: map updates since `pram map`.
    Returns the statistics."""
    t0 = time.perf_counter() if t0 is None else t0
    t_map = time.perf_counter()
    retired = retired or {}
    scenes = [r.scene for r in results]
    L = max([int(r.global_ids.max()) for r in results if r.num_landmarks] + list(retired) + [0])
    lscene = np.zeros(L, np.int32)
    vrf_fields: list[tuple] = [_RETIRED_VRF] * L
    vrf_names = [""] * L
    for label, scene in retired.items():
        lscene[label - 1] = scenes.index(scene)
    xyz, desc, plab, covis, in_vrf = [], [], [], [], []
    for s, r in enumerate(results):
        ids = r.global_ids
        xyz.append(r.sd.xyz[r.fidx[r.stored]])
        desc.append(r.desc)
        plab.append(ids[r.labels[r.stored]])
        in_vrf.append(r.kept[r.stored])
        lscene[ids - 1] = s
        c = covisibility(r.counts, cfg.covisibility_min_points)
        c[:, :2] = ids[c[:, :2] - 1]
        covis.append(c)
        for label, v, fields in zip(ids, r.vrf, r.vrf_fields):
            vrf_fields[label - 1] = fields
            vrf_names[label - 1] = r.sd.image_names[v]
    model, size, params, q, t = zip(*vrf_fields) if L else ((), (), (), (), ())
    dim = desc[0].shape[1]
    desc_all = np.concatenate(desc)
    cfg_dict = dataclasses.asdict(cfg)
    cfg_dict["landmarks_per_scene"] = {r.scene: r.num_landmarks for r in results}
    m = LandmarkMap(
        map_id="", feature_name=feature_name, descriptor_dim=dim, scene_names=scenes,
        xyz=np.concatenate(xyz), descriptors=desc_all.astype(np.float16),
        point_landmark=np.concatenate(plab).astype(np.int32), landmark_scene=lscene,
        vrf_camera_model=list(model), vrf_camera_size=np.asarray(size, np.int32).reshape(L, 2),
        vrf_camera_params=np.asarray(params).reshape(L, VRF_PARAMS), vrf_qvec=np.asarray(q).reshape(L, 4),
        vrf_tvec=np.asarray(t).reshape(L, 3),
        covisibility=np.concatenate(covis), config=cfg_dict, vrf_image_names=vrf_names,
        point_in_vrf=np.concatenate(in_vrf) if cfg.keep_pruned_for_refinement else None, revision=revision)
    t_encode = time.perf_counter()
    # quantized from the float32 medoids; matching uses what the file decodes to
    encode_map_descriptors(m, cfg.descriptor_encoding, desc_all, cfg.descriptor_pq_subvectors, cfg.seed)
    m.landmarks_id = compute_landmarks_id(feature_name, {
        r.scene: (r.sd.point_ids[r.fidx], r.point_global_labels) for r in results})
    work.root.mkdir(parents=True, exist_ok=True)
    save_map(m, work.map)
    _write_point_labels(work.point_labels, results)

    stats = _stats(m, results, work.map, full_dim or dim, num_keypoints)
    stats["seconds"] = time.perf_counter() - t0
    t_pictures = time.perf_counter()
    # the steps after the scenes' own (SceneLandmarks.timings_s, per scene in "scenes"): the map put
    # together, its descriptors encoded, the files written, the pictures
    stats["timings_s"] = {"assemble": t_encode - t_map, "encode_and_write": t_pictures - t_encode}
    try:
        from .viz import write_landmarks_html, write_topdown_png
        write_landmarks_html(work.landmarks_html, m)
        write_topdown_png(work.landmarks_png, m, [r.up for r in results],
                          removed=[r.sd.xyz[r.fidx[~r.kept]] for r in results])
    except ImportError as e:  # plotly / matplotlib missing: the map is still usable
        logger.warning("landmark pictures skipped: %s", e)
    stats["timings_s"]["pictures"] = time.perf_counter() - t_pictures
    write_json(work.map_stats, stats)
    return stats


def _write_point_labels(path: Path, results: list[SceneLandmarks]) -> None:
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            for r in results:
                g = f.create_group(r.scene)
                g.create_dataset("point3D_ids", data=r.sd.point_ids[r.fidx].astype(np.int64))
                g.create_dataset("labels", data=r.point_global_labels.astype(np.int32))
                g.create_dataset("kept", data=r.kept)
                # per landmark: its label and the pruning radius it was pruned with (a map update keeps
                # both for the landmarks it does not change)
                g.create_dataset("landmark_ids", data=r.global_ids.astype(np.int32))
                g.create_dataset("prune_radius_px", data=np.asarray(r.radii_used, np.float64))


def _descriptor_bytes(m: LandmarkMap) -> int:
    """Bytes of the stored descriptor arrays (codes + scale / codebooks) inside map.h5."""
    store = m.descriptor_store or {"descriptors": np.asarray(m.descriptors, np.float16)}
    return int(sum(np.asarray(v).nbytes for v in store.values()))


def _stats(m: LandmarkMap, results: list[SceneLandmarks], map_path: Path, full_dim: int, num_keypoints: int) -> dict:
    n_obs = sum(r.n_obs for r in results)
    n_pts = sum(len(r.sd.xyz) for r in results)
    n_img = sum(len(r.sd.image_names) for r in results)
    hier = hierarchical_map_bytes(num_keypoints, n_obs, n_pts, n_img, full_dim)
    hier_all = hierarchical_map_bytes(num_keypoints, n_obs, n_pts, n_img, full_dim, all_descriptors=True)
    map_bytes = map_file_bytes(map_path)
    per_scene = {}
    for r in results:
        # filtered points per landmark: a landmark of a handful can never give lambda_i inliers
        sizes = np.bincount(r.labels, minlength=r.num_landmarks)
        per_scene[r.scene] = {
            "landmarks": r.num_landmarks, "landmarks_requested": r.requested,
            "images": len(r.sd.image_names), "points3d_reconstructed": len(r.sd.xyz),
            "points3d_filtered": len(r.fidx), "points3d_kept": len(r.kidx),
            "points3d_distance_outliers": r.distance_outliers,
            "landmark_points_min": int(sizes.min()), "landmark_points_median": float(np.median(sizes)),
            "landmarks_under_64_points": int(np.sum(sizes < 64)),
            "up": r.up.tolist(), "up_method": r.up_method,
            "vrf_coverage_filtered_min": float(r.cov_f.min()), "vrf_coverage_kept_min": float(r.cov_k.min()),
            "vrf_coverage_kept_median": float(np.median(r.cov_k)),
            "vrf_in_view_kept_min": float(r.in_view_k.min()),
            "vrf_in_view_kept_median": float(np.median(r.in_view_k)),
            "images_with_support_64": float(np.mean(r.support_k >= 64)),
            "prune_radius_px_min": float(np.nanmin(r.radii_used)) if np.isfinite(r.radii_used).any() else None,
            "prune_radius_px_median": float(np.nanmedian(r.radii_used)) if np.isfinite(r.radii_used).any() else None,
            "prune_radius_px_max": float(np.nanmax(r.radii_used)) if np.isfinite(r.radii_used).any() else None,
            "auto_trials": r.trials,
            "timings_s": r.timings_s,
        }
    filtered = sum(len(r.fidx) for r in results)
    kept = sum(len(r.kidx) for r in results)
    active = sum(r.num_landmarks for r in results)
    return {
        # landmarks with points (a map update may leave labels without points: landmark_ids counts them)
        "landmarks": active, "landmark_ids": m.num_landmarks, "vrfs": active, "points3d_reconstructed": n_pts,
        "points3d_filtered": filtered, "points3d_kept": kept,
        "points3d_distance_outliers": sum(r.distance_outliers for r in results),
        # kept (in a VRF) + the pruned ones kept for the refinement (LandmarkConfig.keep_pruned_for_refinement)
        "points3d_stored": m.num_points, "map_bytes": map_bytes,
        "hierarchical_map_bytes": hier["total"], "ratio": map_bytes / hier["total"] if hier["total"] else None,
        "hierarchical_map_parts": hier,
        # what hloc's feature file really holds (a descriptor for every keypoint), the paper's baseline
        "hierarchical_map_bytes_all_descriptors": hier_all["total"],
        "ratio_all_descriptors": map_bytes / hier_all["total"] if hier_all["total"] else None,
        "pruned_share": 1 - kept / filtered if filtered else 0.0,
        # over every landmark of every scene: the share of its kept points its VRF observes / has in view
        "vrf_coverage_kept_min": min(float(r.cov_k.min()) for r in results),
        "vrf_in_view_kept_min": min(float(r.in_view_k.min()) for r in results),
        "map_id": m.map_id, "landmarks_id": m.landmarks_id, "feature_name": m.feature_name, "descriptor_dim": m.descriptor_dim,
        "descriptor_encoding": m.descriptor_encoding, "descriptor_bytes": _descriptor_bytes(m),
        "reference_images": n_img, "scenes": per_scene, "revision": m.revision,
    }
