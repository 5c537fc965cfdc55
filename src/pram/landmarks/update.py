"""The landmark map of an updated reference model, with the landmarks kept (`pram update`).

Every 3D point the previous map labelled keeps its landmark. A new point (an id the previous model did
not have) that passes the covariance filter joins the landmark of the nearest labelled point on the
scene's ground plane when it lies within LandmarkConfig.update_new_ground_factor x the scene's BIRCH
subcluster radius of it; the points farther away are new ground, clustered on their own into new
landmarks at the scene's landmark density, with labels after every label the map ever had. A landmark
left without points keeps its label, unused (`write_landmark_map(retired=...)`): the localizer never
makes it a candidate, and no later landmark takes its label. VRFs are chosen again everywhere (a
changed image set can move them); pruning runs again only for the landmarks whose points or
observations changed, the others keep their points' flags and radii. A new scene is built as
`pram map` builds one, its labels after the map's.
"""
from __future__ import annotations

import hashlib
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import pycolmap
from scipy.spatial import cKDTree

from .. import PramError
from ..config import LandmarkConfig
from ..quantization import check_encoding
from ..work import WorkDir
from .build import (PruningReuse, SceneData, SceneLandmarks, _feature_group, build_scene, describe_scene,
                    scene_arrays, write_landmark_map)
from .cluster import birch_threshold_for, cluster_points
from .filter import keep_mask
from .ground import clustering_features, estimate_up

logger = logging.getLogger("pram")


@dataclass
class PreviousScene:
    """What the map an update starts from holds of one scene."""
    sd: SceneData  # the previous reference model (image names as the updated one names them)
    labels: dict[int, int]  # point3D id -> landmark label, every labelled (filtered) point
    kept: dict[int, bool]  # point3D id -> kept by the pruning
    radii: dict[int, float]  # landmark label -> pruning radius (px)
    up: np.ndarray | None  # the scene's up direction the landmarks were made with


def read_previous_scenes(point_labels: Path, models: dict[str, pycolmap.Reconstruction],
                         ups: dict[str, list[float]]) -> dict[str, PreviousScene]:
    """The previous map's scenes: point_labels.h5, the previous models and the ups of map_stats.json."""
    out = {}
    with h5py.File(point_labels, "r") as f:
        groups = list(f)
        for scene, rec in models.items():
            g = f[scene] if scene in f else f[groups[0]] if len(groups) == 1 == len(models) else None
            if g is None:
                raise PramError(f"{point_labels} has no labels for scene {scene!r}")
            ids = g["point3D_ids"][()].astype(np.int64).tolist()
            labels = dict(zip(ids, g["labels"][()].astype(np.int64).tolist()))
            kept = dict(zip(ids, g["kept"][()].astype(bool).tolist()))
            radii = dict(zip(g["landmark_ids"][()].astype(np.int64).tolist(),
                             g["prune_radius_px"][()].astype(np.float64).tolist())) if "landmark_ids" in g else {}
            up = ups.get(scene)
            out[scene] = PreviousScene(scene_arrays(rec), labels, kept, radii,
                                       None if up is None else np.asarray(up, np.float64))
    return out


def landmark_signatures(sd: SceneData, labels: dict[int, int]) -> dict[int, str]:
    """label -> a hash of its points' observations (point id, image name, keypoint index)."""
    lab = np.asarray([labels.get(int(p), 0) for p in sd.point_ids], np.int64)
    names = np.asarray(sd.image_names, dtype=object)
    obs_lab = lab[sd.obs_point] if len(sd.obs_point) else np.zeros(0, np.int64)
    out = {}
    for label in np.unique(lab[lab > 0]):
        m = obs_lab == label
        rows = sorted(zip(sd.point_ids[sd.obs_point[m]].tolist(), names[sd.obs_image[m]].tolist(),
                          sd.obs_keypoint[m].tolist()))
        out[int(label)] = hashlib.sha1(repr(rows).encode()).hexdigest()
    return out


def _new_point_labels(sd: SceneData, prev: PreviousScene, xy: np.ndarray, cfg: LandmarkConfig, next_label: int
                      ) -> tuple[np.ndarray, dict]:
    """(P,) label of every point of the updated model (0: not a landmark point) and what was done."""
    lab = np.asarray([prev.labels.get(int(p), 0) for p in sd.point_ids], np.int64)
    labelled = np.nonzero(lab > 0)[0]
    if len(labelled) == 0:
        raise PramError("no 3D point the map labelled is left in the scene")
    new = ~np.isin(sd.point_ids, prev.sd.point_ids)
    cand = np.nonzero(new & keep_mask(sd.xyz, cfg)[0])[0]
    info = {"points_new": int(new.sum()), "points_joined": 0, "points_new_ground": 0, "landmarks_new": []}
    if len(cand) == 0:
        return lab, info
    active = len(np.unique(lab[labelled]))
    _, j = cKDTree(xy[labelled]).query(xy[cand], k=1)
    nearest = lab[labelled][j]
    # new ground is judged on the ground plane alone (the first two features), in the units its radius
    # comes from; joining and clustering use every feature (the viewing direction with direction_weight)
    d, _ = cKDTree(xy[labelled, :2]).query(xy[cand, :2], k=1)
    radius = cfg.update_new_ground_factor * birch_threshold_for(xy[labelled, :2], active)
    ground = d > radius
    if ground.sum() >= max(1, cfg.update_min_new_ground_points):
        per_landmark = len(labelled) / active
        n = max(1, int(round(ground.sum() / per_landmark)))
        fresh = cluster_points(xy[cand[ground]], n, cfg.clustering, cfg.birch_threshold, cfg.seed,
                               cfg.birch_weighted)
        nearest[ground] = next_label + fresh
        info["points_new_ground"] = int(ground.sum())
        info["landmarks_new"] = sorted(int(v) for v in np.unique(next_label + fresh))
    lab[cand] = nearest
    info["points_joined"] = int(len(cand) - info["points_new_ground"])
    return lab, info


def update_scene(scene: str, rec: pycolmap.Reconstruction, ff: h5py.File, cfg: LandmarkConfig,
                 prev: PreviousScene, next_label: int) -> tuple[SceneLandmarks, dict]:
    """The landmarks of an updated scene: the previous labels kept, new points joined or clustered into
    landmarks labelled from next_label on, pruning again only where a landmark changed."""
    sd = scene_arrays(rec)
    if len(sd.xyz) == 0 or len(sd.image_names) == 0:
        raise PramError(f"scene {scene}: the updated reference model has no 3D points or no registered images")
    up, up_method = (prev.up, "kept") if prev.up is not None else estimate_up(sd.R, sd.centers)
    xy = clustering_features(sd.xyz, sd.obs_point, sd.obs_image, sd.centers, up, cfg.direction_weight)
    try:
        lab, info = _new_point_labels(sd, prev, xy, cfg, next_label)
    except PramError as e:
        raise PramError(f"scene {scene}: {e}") from None
    fidx = np.nonzero(lab > 0)[0]
    ids, local = np.unique(lab[fidx], return_inverse=True)
    before = landmark_signatures(prev.sd, prev.labels)
    after = landmark_signatures(sd, {int(sd.point_ids[i]): int(lab[i]) for i in fidx})
    changed = np.asarray([before.get(int(i)) != after.get(int(i)) for i in ids], bool)
    reuse = PruningReuse(
        kept=np.asarray([prev.kept.get(int(p), True) for p in sd.point_ids[fidx]], bool),
        radii=np.asarray([prev.radii.get(int(i), np.nan) for i in ids], np.float64), prune=changed)
    r = describe_scene(scene, sd, fidx, local.astype(np.int64), ff, cfg, up, up_method, len(ids), [], reuse)
    r.landmark_ids = ids.astype(np.int64)
    info["landmarks_changed"] = sorted(int(i) for i in ids[changed])
    return r, info


def update_landmark_map(models: dict[str, pycolmap.Reconstruction], features_path: Path, out: WorkDir,
                        cfg: LandmarkConfig, feature_name: str, previous: dict[str, PreviousScene],
                        num_labels: int, label_scenes: dict[int, str], revision: int) -> tuple[dict, dict]:
    """The map of the updated models written into `out` (map.h5, point_labels.h5, map_stats.json,
    pictures): scenes in `previous` keep their landmarks (update_scene), the others are built anew with
    labels after num_labels (the labels the previous map had; label_scenes: their scenes). Labels left
    without points stay retired. Returns (map_stats, what changed per scene)."""
    check_encoding(cfg.descriptor_encoding)
    t0 = time.perf_counter()
    results, changes = [], {}
    next_label = num_labels + 1
    with h5py.File(features_path, "r") as ff:
        full_dim = int(ff.attrs.get("descriptor_dim", 0))
        for scene, rec in models.items():
            if scene in previous:
                r, info = update_scene(scene, rec, ff, cfg, previous[scene], next_label)
            else:
                r = build_scene(scene, rec, ff, cfg)
                r.landmark_ids = next_label + np.arange(r.num_landmarks, dtype=np.int64)
                info = {"landmarks_new": r.landmark_ids.tolist(), "new_scene": True}
            next_label = max(next_label, int(r.global_ids.max()) + 1)
            results.append(r)
            changes[scene] = info
            logger.info("scene %s: %d landmarks (%d new, %d changed), %d points kept", scene, r.num_landmarks,
                        len(info.get("landmarks_new", [])), len(info.get("landmarks_changed", [])), len(r.kidx))
        all_keypoints = sum(int(_feature_group(ff, n, r.scene)["keypoints"].shape[0])
                            for r in results for n in r.sd.image_names)
    used = {int(i) for r in results for i in r.global_ids}
    retired = {label: scene for label, scene in label_scenes.items() if label not in used}
    stats = write_landmark_map(results, out, cfg, feature_name, full_dim, all_keypoints, t0, retired, revision)
    stats["landmarks_retired"] = sorted(retired)
    return stats, changes
