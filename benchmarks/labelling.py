"""How faithful the ground-truth labels of recognition precision are, measured where the truth is known.

    python benchmarks/labelling.py WORK [--neighbors 0 5 10] [--radius 3]

Recognition precision labels a query keypoint from the query's GT pose: the landmark of a map point
projecting within `radius` pixels, among the points seen by the `neighbors` reference images nearest to
the query (0: every point, occluded ones too). On a reference image the true label of each keypoint is
known (its triangulated 3D point's landmark, else 0), so the same rule is applied to every reference
image, leaving the image itself out of the visibility test, and compared with the true labels. The
agreement is the precision a recognizer that reproduced the training labels exactly would score.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def agreement(work: Path, neighbors: list[int], radius: float) -> dict[int, dict[str, float]]:
    """Agreement with the true labels for each visibility neighbour count (the WORK is read once)."""
    import pycolmap
    from pram.datasets.layout import Camera
    from pram.recognition.precision import labelled_points, query_labels
    from pram.recognition.samples import load_reference_samples, scene_models
    points = labelled_points(work)
    samples = {s.name: s for s in load_reference_samples(work)}
    models = scene_models(work)
    recs = {i: pycolmap.Reconstruction(str(d)) for i, d in enumerate(models.values())}
    views = points.views
    counts = {n: {"agree": 0, "labelled": 0, "total": 0} for n in neighbors}
    for j, name in enumerate(views.names):
        scene = int(views.scene[j])
        s = samples.get(name) or samples.get(f"{points.scene_names[scene]}/{name}")
        if s is None:
            continue
        rec = recs[scene]
        img = rec.find_image_with_name(name)
        m = np.asarray(img.cam_from_world().matrix())
        K = Camera.from_pycolmap(rec.cameras[img.camera_id]).K
        for n in neighbors:
            xyz, lab = points.visible_from(scene if len(models) > 1 else None, m[:, :3], m[:, 3], n,
                                           exclude_view=j)
            gt = query_labels(s.keypoints, xyz, lab, K, m[:, :3], m[:, 3], s.image_size, radius)
            c = counts[n]
            c["agree"] += int((gt == s.labels).sum())
            c["labelled"] += int((gt > 0).sum())
            c["total"] += len(gt)
    return {n: {"agreement": c["agree"] / max(c["total"], 1), "labelled_share": c["labelled"] / max(c["total"], 1),
                "keypoints": c["total"]} for n, c in counts.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("work", type=Path)
    ap.add_argument("--neighbors", type=int, nargs="+", default=[0, 5, 10])
    ap.add_argument("--radius", type=float, default=3.0)
    args = ap.parse_args()
    from pram import PramError
    try:
        rows = list(agreement(args.work, args.neighbors, args.radius).items())
    except PramError as e:
        sys.exit(f"error: {e}")
    print("| visibility neighbours | agreement with the true labels | labelled share | keypoints |")
    print("|---|---|---|---|")
    for n, r in rows:
        print(f"| {n or 'all points'} | {r['agreement']:.3f} | {r['labelled_share']:.3f} | {r['keypoints']:,} |")


if __name__ == "__main__":
    main()
