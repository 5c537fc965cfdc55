"""Recognition precision@1 on query keypoints (paper Sec. 4, Table "recognition"). EVALUATION ONLY.

Ground truth of a query keypoint, from the query's GT pose: the landmark of the nearest labelled map
3D point projecting within `radius_px` (EvalConfig.recognition_radius_px = 5) and in front of the
camera, else 0. Only points the query can see take part: without depth, a point counts as visible when
one of the `visibility_neighbors` (EvalConfig, 10) reference images nearest to the query (viewing
directions within 60 degrees) observes it; 0 uses every point, occluded ones included. The rule was
checked against labels made as the training labels are (the query matched to its nearest reference
images, `benchmarks/labelling.py --match-truth`): on 7Scenes (SfM pseudo GT) it agrees with them on
72 % of keypoints at 3 px and 85 % at 5 px (the query GT poses and the map disagree by a pixel or two). The paper
reports #correct keypoints / #all keypoints, so `precision_at_1` counts every keypoint (label-0 ones
included), with the recognizer's predicted label (`model.predicted_labels`); `precision_at_1_labelled`
counts only keypoints with a GT landmark.

The labelled points should be all points that label training keypoints (WORK/sfm + point_labels.h5,
pruned ones included, see `labels.labelled_points`): the pruned map alone would leave most keypoints at
0. `labels.labelled_points` and `labels.LabelledPoints` hold map data only (points, labels, reference
views); training uses them too, to label the reference keypoints without a 3D point by the same rule
under the reference images' own poses (`samples.densified_labels`). Only the query GT poses are
evaluation-only.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from ..features.base import Features
from ..geometry import project_pinhole
from .labels import LabelledPoints, nearest_labels
from .model import predicted_labels


def query_labels(keypoints: np.ndarray, xyz: np.ndarray, labels: np.ndarray, K: np.ndarray, R: np.ndarray,
                 t: np.ndarray, image_size: tuple[int, int], radius_px: float = 5.0) -> np.ndarray:
    """GT label of each keypoint (OpenCV pixel convention, K in the same convention)."""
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
