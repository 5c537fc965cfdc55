from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pycolmap
import pytest

from pram import PramError
from pram.cli import main
from pram.config import PramConfig
from pram.datasets.layout import load_datasets, read_colmap_text_model
from pram.evaluation.align import umeyama, work_camera_centres
from pram.features.io import read_keypoints_group
from pram.mapping.build import build_reference_models
from pram.mapping.reconstruction import pairs_exhaustive
from pram.mapping.sfm import reconstruct_unposed
from pram.work import WorkDir
from helpers import tiny_dataset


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


# pram map --mapper -----------------------------------------------------------------------------
def _run_cli(capsys, *argv) -> tuple[int, str, list[str]]:
    """(exit code, stdout, the error lines of stderr without the progress bars)."""
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    lines = [ln for ln in out.err.replace("\r", "\n").splitlines() if ln.strip() and "/s]" not in ln
             and "?" not in ln[:40] and not ln.startswith(("WARNING", "INFO"))]
    return code, out.out, lines


def _images_folder(src: Path, root: Path) -> Path:
    """A plain folder of a dataset's mapping images: no poses, no intrinsics."""
    root.mkdir(parents=True)
    for n in (src / "mapping.txt").read_text().split():
        (root / n).symlink_to(src / "images" / n)
    return root


def test_sfm_global_mapper(shared_data, tmp_path, capsys, monkeypatch):
    """`pram map IMAGES_DIR --mapper global`: the 7 fountain images, without poses or intrinsics, mapped by
    pycolmap's global mapper (GLOMAP); the summary says so, the cameras are the GT's up to a similarity."""
    src = shared_data("strecha-fountain-p11")
    images = _images_folder(src, tmp_path / "fountain")
    work = tmp_path / "W"
    code, out, err = _run_cli(capsys, "map", images, "--out", work, "--mapper", "global", "--features", "sift",
                              "--landmarks", 3)
    assert code == 0, err
    assert "global SfM" in out
    scene = json.loads((work / "map_summary.json").read_text())["scenes"]["dataset"]
    assert scene["mapper"] == "global" and scene["method"] == "global SfM"
    assert scene["images_registered"] >= 6 and scene["images"] == 7 and scene["points3d"] > 1000
    assert scene["mean_reprojection_error_px"] < 1.5
    rec = pycolmap.Reconstruction(str(work / "sfm"))
    assert rec.num_reg_images() == scene["images_registered"]
    assert json.loads((work / "datasets.json").read_text())["config"]["sfm"]["mapper"] == "global"
    assert (work / "map.h5").is_file()
    # the focal length the mapper refined from its 1.2 x max(W, H) guess, and the camera centres
    focal = float(scene["camera_refined"].split()[0])
    assert abs(focal - 1380.9) < 0.03 * 1380.9, scene["camera_refined"]
    _, gt = read_colmap_text_model(src / "gt")
    centres = work_camera_centres(WorkDir(work))
    names = sorted(centres)
    a, b = np.stack([centres[n] for n in names]), np.stack([gt[n].center for n in names])
    residual = np.linalg.norm(umeyama(a, b).apply(a) - b, axis=1)
    spread = np.linalg.norm(b - b.mean(0), axis=1).mean()
    assert np.median(residual) < 0.02 * spread, (residual, spread)

    # a global mapper that makes no model: a one-line PramError as the incremental path's
    monkeypatch.setattr(pycolmap, "global_mapping", lambda *args, **kwargs: {})
    with h5py.File(work / "features.h5", "r") as f:
        feats = {n: read_keypoints_group(f[n]) for n in names}
    cfg = PramConfig().updated({"sfm": {"mapper": "global"}})
    with pytest.raises(PramError, match="the global mapper made no model") as e:
        reconstruct_unposed(names, {}, feats, work / "matches.h5", pairs_exhaustive(names), tmp_path / "out", cfg)
    assert "\n" not in str(e.value)


def test_sfm_mapper_bad_values(tmp_path, capsys):
    """--mapper / --set sfm.mapper other than incremental|global: one line, before any work."""
    ds = tiny_dataset(tmp_path / "ds")
    cases = {"--mapper bogus": ["--mapper", "bogus"], "--set": ["--set", "sfm.mapper=bogus"]}
    for what, args in cases.items():
        work = tmp_path / what.replace(" ", "_")
        code, _, err = _run_cli(capsys, "map", ds, "--out", work, *args)
        assert code == 1, (what, err)
        assert len(err) == 1 and err[0].startswith("pram: error:") and "incremental, global" in err[0] \
            and "'bogus'" in err[0], (what, err)
        assert not (work / "features.h5").exists() and not (work / "map.h5").exists()
    code, _, err = _run_cli(capsys, "map", ds, "--out", tmp_path / "W", "--mapper", "global",
                            "--set", "sfm.mapper=incremental")
    assert code == 1 and len(err) == 1 and "disagree" in err[0], err
