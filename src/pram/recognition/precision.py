"""Recognition precision@1 on query keypoints (paper Sec. 4, Table "recognition"). EVALUATION ONLY.

Ground truth of a query keypoint, from the query's GT pose: the landmark of the nearest labelled map
3D point projecting within `radius_px` (EvalConfig.recognition_radius_px = 5) and in front of the
camera, else 0. Only points the query can see take part: without depth, a point counts as visible when
one of the `visibility_neighbors` (EvalConfig, 10) reference images nearest to the query (viewing
directions within 60 degrees) observes it; 0 uses every point, occluded ones included. The rule was
checked against labels made as the training labels are (the query matched to its nearest reference
images, `benchmarks/labelling.py --match-truth`): on 7Scenes it agrees with them on 61 % of keypoints
at 3 px and 71 % at 5 px, because the query GT poses and the map disagree by a few pixels. The paper
reports #correct keypoints / #all keypoints, so `precision_at_1` counts every keypoint (label-0 ones
included), with the recognizer's predicted label (`model.predicted_labels`); `precision_at_1_labelled`
counts only keypoints with a GT landmark.

The labelled points should be all points that label training keypoints (WORK/sfm + point_labels.h5,
pruned ones included, see `labelled_points`): the pruned map alone would leave most keypoints at 0.
`labelled_points` and `LabelledPoints` hold map data only (points, labels, reference views); training
uses them too, to label the reference keypoints without a 3D point by the same rule under the
reference images' own poses (`samples.densified_labels`). Only the query GT poses are evaluation-only.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .. import PramError
from ..features.base import Features
from ..geometry import camera_center, project_pinhole
from ..work import WorkDir
from .model import predicted_labels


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


def labelled_points(work: Path | str) -> LabelledPoints:
    """Every labelled 3D point of WORK (sfm/ models + point_labels.h5)."""
    import pycolmap
    from .samples import read_point_labels, scene_models
    work = Path(work)
    models = scene_models(work)
    labels_of = read_point_labels(WorkDir(work).point_labels, list(models))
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


def query_labels(keypoints: np.ndarray, xyz: np.ndarray, labels: np.ndarray, K: np.ndarray, R: np.ndarray,
                 t: np.ndarray, image_size: tuple[int, int], radius_px: float = 5.0) -> np.ndarray:
    """GT label of each keypoint (OpenCV pixel convention, K in the same convention)."""
    from .samples import nearest_labels
    out = np.zeros(len(keypoints), np.int64)
    if len(xyz) == 0 or len(keypoints) == 0:
        return out
    uv, z = project_pinhole(xyz, R, t, K)
    front = z > 1e-6
    uv, lab = uv[front], labels[front]
    w, h = image_size
    inside = (uv[:, 0] > -radius_px) & (uv[:, 0] < w + radius_px) & (uv[:, 1] > -radius_px) & (uv[:, 1] < h + radius_px)
    return nearest_labels(uv[inside], lab[inside], keypoints, radius_px)


def labels_and_predictions(model: Any, points: LabelledPoints | Any, query_features: Features, K: np.ndarray,
                           R: np.ndarray, t: np.ndarray, scene: str | int | None = None,
                           radius_px: float = 5.0, probabilities: np.ndarray | None = None,
                           visibility_neighbors: int = 10, max_tokens: int | None = None
                           ) -> tuple[np.ndarray, np.ndarray]:
    """The GT label and the predicted label of every keypoint of one query (see recognition_precision)."""
    if not isinstance(points, LabelledPoints):
        points = LabelledPoints.from_map(points)
    xyz, lab = points.visible_from(scene, R, t, visibility_neighbors)
    f = query_features
    gt = query_labels(f.keypoints, xyz, lab, K, R, t, f.image_size, radius_px)
    if probabilities is None:
        probabilities = model.predict(f.keypoints, f.descriptors, f.image_size, max_tokens=max_tokens)
    share = float(getattr(getattr(model, "config", None), "train_label0_share", 0.0))
    pred = np.asarray(predicted_labels(probabilities, share)) if len(gt) else np.zeros(0, np.int64)
    return gt, pred


def recognition_precision(model: Any, points: LabelledPoints | Any, query_features: Features, K: np.ndarray,
                          R: np.ndarray, t: np.ndarray, scene: str | int | None = None,
                          radius_px: float = 5.0, probabilities: np.ndarray | None = None,
                          visibility_neighbors: int = 10, max_tokens: int | None = None) -> dict[str, Any]:
    """Precision@1 of one query. points: LabelledPoints or a LandmarkMap; K, R, t: the query's GT
    intrinsics and world->camera pose; probabilities: the model's output if already computed, else
    the model's prediction with max_tokens (as the localizer's recognition_max_keypoints)."""
    gt, pred = labels_and_predictions(model, points, query_features, K, R, t, scene, radius_px, probabilities,
                                      visibility_neighbors, max_tokens)
    ok = pred == gt
    lab_mask = gt > 0
    return {"keypoints": int(len(gt)), "labelled": int(lab_mask.sum()), "correct": int(ok.sum()),
            "correct_labelled": int(ok[lab_mask].sum()),
            "precision_at_1": float(ok.mean()) if len(gt) else float("nan"),
            "precision_at_1_labelled": float(ok[lab_mask].mean()) if lab_mask.any() else float("nan"),
            "predicted_zero": int((pred == 0).sum()), "gt_zero": int((~lab_mask).sum())}


def aggregate_precision(results: Sequence[dict[str, Any]]) -> dict[str, float]:
    """Pooled over all keypoints (#correct / #all, the paper's definition) and the mean per query."""
    if not results:
        return {"precision_at_1": float("nan"), "precision_at_1_labelled": float("nan"),
                "mean_per_query": float("nan"), "mean_per_query_labelled": float("nan"), "queries": 0}
    n = sum(r["keypoints"] for r in results)
    nl = sum(r["labelled"] for r in results)
    per_q = [r["precision_at_1"] for r in results if r["keypoints"]]
    per_ql = [r["precision_at_1_labelled"] for r in results if r["labelled"]]
    return {"precision_at_1": sum(r["correct"] for r in results) / max(n, 1),
            "precision_at_1_labelled": sum(r["correct_labelled"] for r in results) / max(nl, 1),
            "mean_per_query": float(np.mean(per_q)) if per_q else float("nan"),
            "mean_per_query_labelled": float(np.mean(per_ql)) if per_ql else float("nan"),
            "queries": len(results), "keypoints": n, "labelled_share": nl / max(n, 1)}
