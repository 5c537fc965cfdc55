from __future__ import annotations

import numpy as np
import pytest

from pram import PramError
from pram.datasets.layout import expand_dataset_args, load_dataset, load_datasets, read_queries_with_intrinsics
from pram.geometry import Camera
from pram.io_utils import read_image
from helpers import tiny_dataset


def test_roundtrip_good_dataset(tmp_path):
    root = tiny_dataset(tmp_path / "ds")
    ds = load_dataset(root)
    assert len(ds.mapping) == 4 and len(ds.queries) == 2
    assert ds.has_mapping_poses
    for n in ds.mapping + ds.queries:
        assert ds.cameras[n].model == "PINHOLE"
        assert np.allclose(ds.poses[n].R @ ds.poses[n].R.T, np.eye(3), atol=1e-9)
    img = ds.read_image(ds.mapping[0])
    assert img.shape == (48, 64, 3) and img.dtype == np.uint8


def test_gt_poses_survive_write_and_read(tmp_path):
    from pram.datasets.layout import write_dataset
    root = tiny_dataset(tmp_path / "ds")
    ds = load_dataset(root)
    write_dataset(tmp_path / "copy", ds.cameras, ds.poses, ds.mapping, ds.queries)
    (tmp_path / "copy" / "images").rmdir()
    (tmp_path / "copy" / "images").symlink_to(root / "images")
    ds2 = load_dataset(tmp_path / "copy")
    for n in ds.mapping:
        assert np.allclose(ds.poses[n].R, ds2.poses[n].R, atol=1e-10)
        assert np.allclose(ds.poses[n].t, ds2.poses[n].t, atol=1e-10)


def test_missing_folder(tmp_path):
    with pytest.raises(PramError, match="not found"):
        load_dataset(tmp_path / "nope")


def test_missing_images_folder(tmp_path):
    (tmp_path / "x").mkdir()
    with pytest.raises(PramError, match="no images/ folder"):
        load_dataset(tmp_path / "x")


def test_image_listed_but_absent(tmp_path):
    root = tiny_dataset(tmp_path / "ds")
    (root / "images" / "img001.png").unlink()
    with pytest.raises(PramError, match="listed but absent"):
        load_dataset(root)


def test_unreadable_image(tmp_path):
    root = tiny_dataset(tmp_path / "ds")
    (root / "images" / "img000.png").write_bytes(b"not a png at all")
    ds = load_dataset(root)
    with pytest.raises(PramError, match="cannot read image"):
        ds.read_image("img000.png")
    (root / "images" / "img000.png").write_bytes(b"")
    with pytest.raises(PramError, match="cannot read image"):
        read_image(root / "images" / "img000.png")


def test_unsupported_camera_model(tmp_path):
    root = tiny_dataset(tmp_path / "ds")
    txt = (root / "gt" / "cameras.txt").read_text().replace("PINHOLE", "FISHEYE_FOV", 1)
    (root / "gt" / "cameras.txt").write_text(txt)
    with pytest.raises(PramError, match="unsupported camera model 'FISHEYE_FOV'"):
        load_dataset(root)


def test_wrong_parameter_count(tmp_path):
    q = tmp_path / "q.txt"
    q.write_text("a.jpg PINHOLE 640 480 500 500 320\n")
    with pytest.raises(PramError, match="needs 4 parameters"):
        read_queries_with_intrinsics(q)


def test_duplicate_names(tmp_path):
    root = tiny_dataset(tmp_path / "ds")
    (root / "mapping.txt").write_text("img000.png\nimg001.png\nimg000.png\n")
    with pytest.raises(PramError, match="duplicate"):
        load_dataset(root)


def test_mapping_and_query_overlap(tmp_path):
    root = tiny_dataset(tmp_path / "ds")
    (root / "queries.txt").write_text("img000.png\n")
    with pytest.raises(PramError, match="both as mapping and query"):
        load_dataset(root)


def test_query_without_intrinsics(tmp_path):
    root = tiny_dataset(tmp_path / "ds")
    (root / "queries_with_intrinsics.txt").write_text("")
    import shutil
    shutil.rmtree(root / "gt")
    with pytest.raises(PramError, match="no intrinsics"):
        load_dataset(root)


def test_multi_scene_prefix(tmp_path):
    tiny_dataset(tmp_path / "group" / "a")
    tiny_dataset(tmp_path / "group" / "b", seed=1)
    assert [p.name for p in expand_dataset_args([tmp_path / "group"])] == ["a", "b"]
    sets = load_datasets([tmp_path / "group"])
    assert [s.prefix for s in sets] == ["a/", "b/"]
    single = load_datasets([tmp_path / "group" / "a"])
    assert single[0].prefix == ""


def test_camera_validation():
    with pytest.raises(PramError):
        Camera("PINHOLE", 0, 480, np.array([1, 1, 1, 1.0]))
    with pytest.raises(PramError):
        Camera("PINHOLE", 640, 480, np.array([np.nan, 1, 1, 1.0]))
    K = Camera("SIMPLE_RADIAL", 640, 480, np.array([500, 320, 240, 0.01])).K
    assert K[0, 0] == 500 and K[1, 1] == 500 and K[0, 2] == 320
