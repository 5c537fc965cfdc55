"""Do a dataset's ground-truth poses agree with what its images say? (own-place issue, 7Scenes)

For a reference model whose tracks come from the images (an SfM WORK from `pram map DATASET --sfm`, or
the posed map's triangulation), compare its relative rotations with the GT's, then bundle-adjust the
same tracks starting from the GT poses (intrinsics fixed; then focal free) and see where the poses go.
An exact GT stays put; a GT the images disagree with moves to the images' own solution. Relative
rotations need no alignment, so the answer does not depend on how the SfM frame is aligned.

    python benchmarks/gt_consistency.py WORK_OR_MODEL ../shared/data/DATASET [more pairs...]
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np
import pycolmap

from pram.evaluation.metrics import load_gt_poses
from pram.geometry import rotation_angle_deg


def relative_rotation_stats(rec: pycolmap.Reconstruction, gt: dict, min_angle: float = 10.0) -> dict:
    """Over all pairs of registered images: the discrepancy between model and GT relative rotations,
    and the ratio of their angles for pairs the GT turns by more than `min_angle` degrees."""
    rot = {rec.images[i].name: rec.images[i].cam_from_world().rotation.matrix() for i in rec.reg_image_ids()}
    names = sorted(n for n in rot if n in gt)
    disc, ratio = [], []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            r_model = rot[b] @ rot[a].T
            r_gt = gt[b].R @ gt[a].R.T
            disc.append(rotation_angle_deg(r_model.T @ r_gt))
            if rotation_angle_deg(r_gt) > min_angle:
                ratio.append(rotation_angle_deg(r_model) / rotation_angle_deg(r_gt))
    return {"pairs": len(disc), "discrepancy_deg": float(np.median(disc)),
            "angle_ratio": float(np.median(ratio)) if ratio else float("nan")}


def _median_reprojection_px(rec: pycolmap.Reconstruction) -> float:
    """Median over all observations; a point behind a camera counts as infinitely far off."""
    errors = []
    for pt in rec.points3D.values():
        for el in pt.track.elements:
            image = rec.images[el.image_id]
            xy = rec.cameras[image.camera_id].img_from_cam(image.cam_from_world() * pt.xyz)
            errors.append(np.inf if xy is None else np.linalg.norm(xy - image.points2D[el.point2D_idx].xy))
    return float(np.median(errors))


def start_at_gt(rec: pycolmap.Reconstruction, gt: dict) -> None:
    """Every registered image at its GT pose, every point re-triangulated (linear) from those poses."""
    for image_id in rec.reg_image_ids():
        image = rec.images[image_id]
        pose = gt[image.name]
        rec.frames[image.frame_id].rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(pose.R), pose.t)
    proj = {}
    for image_id in rec.reg_image_ids():
        image = rec.images[image_id]
        proj[image_id] = rec.cameras[image.camera_id].calibration_matrix() @ image.cam_from_world().matrix()
    for pt in rec.points3D.values():
        rows = []
        for el in pt.track.elements:
            x, y = rec.images[el.image_id].points2D[el.point2D_idx].xy
            P = proj[el.image_id]
            rows += [x * P[2] - P[0], y * P[2] - P[1]]
        X = np.linalg.svd(np.array(rows))[2][-1]
        pt.xyz = X[:3] / X[3]


def bundle_adjust(rec: pycolmap.Reconstruction, refine_focal: bool) -> None:
    options = pycolmap.BundleAdjustmentOptions(refine_focal_length=refine_focal, refine_principal_point=False,
                                               refine_extra_params=False)
    options.print_summary = False
    pycolmap.bundle_adjustment(rec, options)


def model_dir(path: Path) -> Path:
    return path / "sfm" if (path / "sfm" / "images.bin").exists() else path


def rows_for(model: Path, dataset: Path) -> list[tuple]:
    gt = load_gt_poses(dataset / "gt")
    rec = pycolmap.Reconstruction(str(model_dir(model)))
    out = []

    def row(label):
        s = relative_rotation_stats(rec, gt)
        focal = next(iter(rec.cameras.values())).params[0]
        out.append((dataset.name, label, _median_reprojection_px(rec), s["discrepancy_deg"], s["angle_ratio"], focal))

    row("model as built")
    start_at_gt(rec, gt)
    row("GT poses, points re-triangulated")
    bundle_adjust(rec, refine_focal=False)
    row("BA from the GT poses")
    bundle_adjust(rec, refine_focal=True)
    row("BA from the GT poses, focal free")
    return out


def main() -> None:
    logging.getLogger("pycolmap").setLevel(logging.WARNING)
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("pairs", nargs="+", help="MODEL DATASET [MODEL DATASET ...]")
    args = parser.parse_args()
    if len(args.pairs) % 2:
        parser.error("give MODEL DATASET pairs")
    print("| data | poses | median reprojection (px) | relative rotation vs GT, median (deg) "
          "| angle ratio model / GT (pairs > 10 deg) | focal (px) |")
    print("|---|---|---|---|---|---|")
    for model, dataset in zip(args.pairs[::2], args.pairs[1::2]):
        for name, label, reproj, disc, ratio, focal in rows_for(Path(model), Path(dataset)):
            print(f"| {name} | {label} | {reproj:.2f} | {disc:.2f} | {ratio:.3f} | {focal:.1f} |")


if __name__ == "__main__":
    main()
