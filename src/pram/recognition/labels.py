"""The map's labelled 3D points and the labelling rule, shared by training and evaluation.

Map data only (WORK/sfm + WORK/point_labels.h5): every 3D point that labels training keypoints, pruned
ones included, with the reference views that observe it; a keypoint takes the label of the nearest
point projecting within a radius (`nearest_labels`). Training labels the reference keypoints without a
3D point by it under the reference images' own poses (`samples.densified_labels`); the evaluation
labels query keypoints by it under the query's GT pose (`precision`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import h5py
import numpy as np

from .. import PramError
from ..geometry import camera_center
from ..work import WorkDir


def scene_models(work: WorkDir) -> dict[str, Path]:
    """scene name -> COLMAP model folder ('' for the model of a single-scene WORK)."""
    dirs = work.scene_model_dirs()
    return {"": next(iter(dirs.values()))} if len(dirs) == 1 else dirs


def read_point_labels(path: Path, scenes: Sequence[str]) -> dict[str, dict[int, int]]:
    """point_labels.h5 -> scene -> {point3D_id: label}. A single-scene WORK may use any group name."""
    if not path.is_file():
        raise PramError(f"missing {path}; run `pram map` first")
    out: dict[str, dict[int, int]] = {}
    with h5py.File(path, "r") as f:
        groups = list(f.keys())
        for scene in scenes:
            if scene in f:
                g = f[scene]
            elif len(groups) == 1 and len(scenes) == 1:
                g = f[groups[0]]
            else:
                raise PramError(f"{path} has no labels for scene {scene!r} (groups: {', '.join(groups)})")
            ids, labels = g["point3D_ids"][()], g["labels"][()]
            out[scene] = dict(zip(ids.astype(np.int64).tolist(), labels.astype(np.int64).tolist()))
    return out


def nearest_labels(points_xy: np.ndarray, point_labels: np.ndarray, keypoints: np.ndarray, radius_px: float,
                   fill: int = 0) -> np.ndarray:
    """Per keypoint, the label of the nearest of points_xy within radius_px, else `fill`."""
    from scipy.spatial import cKDTree
    out = np.full(len(keypoints), fill, np.int64)
    if len(points_xy) == 0 or len(keypoints) == 0:
        return out
    dist, j = cKDTree(points_xy).query(keypoints, k=1)
    ok = dist <= radius_px
    out[ok] = point_labels[j[ok]]
    return out


@dataclass
class ReferenceViews:
    """Where the reference images are and which labelled points each observes (visibility test)."""
    centers: np.ndarray  # (V, 3)
    directions: np.ndarray  # (V, 3) unit viewing directions (camera z axis in the world)
    scene: np.ndarray  # (V,) int, index into scene_names
    points: list[np.ndarray]  # per view: indices into LabelledPoints.xyz
    names: list[str] = field(default_factory=list)  # image names in their scene's reconstruction


@dataclass
class LabelledPoints:
    xyz: np.ndarray  # (P, 3) in the scene's world frame
    labels: np.ndarray  # (P,) int, 1..L
    scene: np.ndarray  # (P,) int, index into scene_names
    scene_names: list[str]
    views: ReferenceViews | None = None

    def _scene_index(self, scene: str | int | None) -> int | None:
        if scene is None:
            if len(self.scene_names) > 1:
                raise PramError("a multi-scene map needs the query's scene for recognition precision")
            return None
        return self.scene_names.index(scene) if isinstance(scene, str) else int(scene)

    def of_scene(self, scene: str | int | None) -> tuple[np.ndarray, np.ndarray]:
        i = self._scene_index(scene)
        if i is None:
            return self.xyz, self.labels
        keep = self.scene == i
        return self.xyz[keep], self.labels[keep]

    def nearest_views(self, scene: str | int | None, R: np.ndarray, t: np.ndarray, neighbors: int = 10,
                      max_angle_deg: float = 60.0, exclude_view: int | None = None) -> list[int]:
        """Indices into `views` of the `neighbors` reference images nearest to the camera (R, t) whose
        viewing directions are within max_angle_deg of its own (exclude_view: one not to use)."""
        if self.views is None:
            return []
        i = self._scene_index(scene)
        v = self.views
        R = np.asarray(R, np.float64)
        center, direction = camera_center(R, np.asarray(t, np.float64)), R[2]
        dist = np.linalg.norm(v.centers - center, axis=1)
        far = (v.directions @ direction) < np.cos(np.radians(max_angle_deg))
        if i is not None:
            far |= v.scene != i
        dist[far] = np.inf
        if exclude_view is not None:
            dist[exclude_view] = np.inf
        return [int(j) for j in np.argsort(dist, kind="stable")[:neighbors] if np.isfinite(dist[j])]

    def visible_from(self, scene: str | int | None, R: np.ndarray, t: np.ndarray, neighbors: int = 10,
                     max_angle_deg: float = 60.0, exclude_view: int | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
        """Points observed by the nearest reference images (see nearest_views); every point of the
        scene when neighbors is 0 or no views are known."""
        if neighbors <= 0 or self.views is None:
            return self.of_scene(scene)
        near = self.nearest_views(scene, R, t, neighbors, max_angle_deg, exclude_view)
        if not near:
            return np.zeros((0, 3)), np.zeros(0, np.int64)
        idx = np.unique(np.concatenate([self.views.points[j] for j in near]))
        return self.xyz[idx], self.labels[idx]

    @classmethod
    def from_map(cls, m: Any) -> "LabelledPoints":
        """From a LandmarkMap (its kept points only)."""
        lab = np.asarray(m.point_landmark, np.int64)
        return cls(np.asarray(m.xyz, np.float64), lab, np.asarray(m.landmark_scene)[lab - 1],
                   list(m.scene_names))


def labelled_points(work: WorkDir) -> LabelledPoints:
    """Every labelled 3D point of WORK (sfm/ models + point_labels.h5)."""
    import pycolmap
    models = scene_models(work)
    labels_of = read_point_labels(work.point_labels, list(models))
    xyz, lab, sc = [], [], []
    centers, directions, view_scene, view_points, view_names = [], [], [], [], []
    for i, (scene, d) in enumerate(models.items()):
        rec = pycolmap.Reconstruction(str(d))
        index: dict[int, int] = {}
        for pid, lbl in labels_of[scene].items():
            if rec.exists_point3D(pid):
                index[pid] = len(xyz)
                xyz.append(np.asarray(rec.points3D[pid].xyz))
                lab.append(lbl)
                sc.append(i)
        for img in sorted(rec.images.values(), key=lambda im: im.name):
            view_names.append(img.name)
            m = np.asarray(img.cam_from_world().matrix())
            centers.append(camera_center(m[:, :3], m[:, 3]))
            directions.append(m[2, :3])
            view_scene.append(i)
            view_points.append(np.asarray([index[p.point3D_id] for p in img.points2D
                                           if p.has_point3D() and p.point3D_id in index], np.int64))
    names = list(models)
    views = ReferenceViews(np.asarray(centers, np.float64).reshape(-1, 3),
                           np.asarray(directions, np.float64).reshape(-1, 3), np.asarray(view_scene, np.int64),
                           view_points, view_names)
    return LabelledPoints(np.asarray(xyz, np.float64).reshape(-1, 3), np.asarray(lab, np.int64),
                          np.asarray(sc, np.int64), names, views)
