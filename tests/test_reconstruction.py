from __future__ import annotations

import shutil

import numpy as np
import pycolmap
import pytest

from pram.config import PramConfig
from pram.datasets.layout import load_datasets
from pram.mapping.build import build_reference_models
from pram.work import WorkDir


def check_gt_poses_kept(rec: pycolmap.Reconstruction, ds) -> None:
    assert rec.num_reg_images() == len(ds.mapping)
    for img in rec.images.values():
        m = np.asarray(img.cam_from_world().matrix())
        gt = ds.poses[img.name[len(ds.prefix):]]
        assert np.abs(m[:, :3] - gt.R).max() < 1e-9
        assert np.abs(m[:, 3] - gt.t).max() < 1e-9


def test_fountain_reference_model(shared_data, tmp_path):
    ds = load_datasets([shared_data("strecha-fountain-p11")])
    work = tmp_path / "W"
    s = build_reference_models(ds, WorkDir(work), PramConfig())
    scene = s["scenes"]["strecha-fountain-p11"]
    rec = pycolmap.Reconstruction(str(work / "sfm"))
    check_gt_poses_kept(rec, ds[0])
    assert scene["points3d"] == rec.num_points3D() >= 3000
    assert scene["mean_reprojection_error_px"] < 1.5
    # point2D i of an image is keypoint i of features.h5 (+0.5, COLMAP's pixel convention)
    from pram.features.io import read_features
    img = next(iter(rec.images.values()))
    f = read_features(work / "features.h5", img.name)
    xy = np.array([p.xy for p in img.points2D])
    assert np.allclose(xy, f.keypoints + 0.5, atol=1e-4)
    # a second run resumes: nothing extracted or matched again
    s2 = build_reference_models(ds, WorkDir(work), PramConfig())
    assert s2["features"]["extracted"] == 0 and s2["matching"]["matched"] == 0
    assert s2["scenes"]["strecha-fountain-p11"]["points3d"] > 0


@pytest.mark.slow
def test_7scenes_reference_model(shared_data, tmp_path):
    ds = load_datasets([shared_data("7scenes-redkitchen-a")])
    s = build_reference_models(ds, WorkDir(tmp_path / "W"), PramConfig())
    rec = pycolmap.Reconstruction(str(tmp_path / "W" / "sfm"))
    check_gt_poses_kept(rec, ds[0])
    scene = s["scenes"]["7scenes-redkitchen-a"]
    # SfM pseudo GT poses (2026-12-21: 18,399 points, 1.57 px; 20.3k at 1.70 px under the KinectFusion poses)
    assert scene["points3d"] >= 17000 and scene["mean_reprojection_error_px"] < 1.8


@pytest.mark.slow
def test_multi_scene_models(shared_data, tmp_path):
    sets = load_datasets([shared_data("strecha-fountain-p11"), shared_data("strecha-entry-p10")])
    build_reference_models(sets, WorkDir(tmp_path / "W"), PramConfig())
    for ds in sets:
        rec = pycolmap.Reconstruction(str(tmp_path / "W" / "sfm" / ds.name))
        assert all(img.name.startswith(ds.name + "/") for img in rec.images.values())
        check_gt_poses_kept(rec, ds)


@pytest.mark.slow
def test_sfm_without_poses(shared_data, tmp_path):
    src = shared_data("strecha-fountain-p11")
    ds_dir = tmp_path / "fountain-unposed"
    ds_dir.mkdir()
    (ds_dir / "images").symlink_to(src / "images")
    shutil.copy(src / "mapping.txt", ds_dir / "mapping.txt")
    ds = load_datasets([ds_dir])
    assert not ds[0].has_mapping_poses
    s = build_reference_models(ds, WorkDir(tmp_path / "W"), PramConfig())
    scene = s["scenes"]["fountain-unposed"]
    assert scene["method"] == "incremental SfM"
    assert scene["images_registered"] >= 6 and scene["points3d"] > 1000
