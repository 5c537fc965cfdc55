"""Reference models, features.h5 and matches.h5 updated in place of a rebuild (`pram update`).

Removal (`model_without_images`): a model without the listed images; their observations go, points left
with fewer than two go, and the points that lost an observation are triangulated again from the
observations left (so no position still depends on a removed image), their colour taken again from an
image left. Addition (`add_posed_images`, `triangulate_new_images`): posed images join a model in its
world frame and new points are triangulated into it by pycolmap (the existing ones are kept, extended by
the new images' observations). features.h5 and matches.h5 are copied group by group without the removed
images (`copy_features`, `copy_matches`): what an update writes holds nothing else of the old file.
"""
from __future__ import annotations

import copy
import logging
import tempfile
from pathlib import Path
from typing import Callable, Sequence

import h5py
import numpy as np
import pycolmap

from .. import PramError
from ..config import PairsConfig, ReconstructionConfig
from ..features.base import Features
from ..features.io import copy_groups, list_feature_names, read_features_group
from ..geometry import Camera, Pose, model_cameras_poses
from .reconstruction import _link_images, pair_key, pairs_from_poses, triangulate_into

logger = logging.getLogger("pram")

Rename = Callable[[str], str]


def _same(name: str) -> str:
    return name


# ---------------------------------------------------------------------------------------------
# the models


def _copy_image(src: pycolmap.Reconstruction, out: pycolmap.Reconstruction, im: pycolmap.Image, name: str) -> None:
    """Image `im` of src into out (its camera, rig and frame too), under `name`, without 3D points."""
    cam = src.cameras[im.camera_id]
    if not out.exists_camera(cam.camera_id):
        out.add_camera(cam)
    frame = src.frames[im.frame_id]
    rig = src.rigs[frame.rig_id]
    if not out.exists_rig(rig.rig_id):
        out.add_rig(rig)
    if not out.exists_frame(frame.frame_id):
        f = pycolmap.Frame()
        f.frame_id, f.rig_id = frame.frame_id, frame.rig_id
        for d in frame.data_ids:
            f.add_data_id(d)
        f.rig_from_world = frame.rig_from_world
        out.add_frame(f)
    points = pycolmap.Point2DList([pycolmap.Point2D(p.xy) for p in im.points2D])
    new = pycolmap.Image(name=name, points2D=points, camera_id=im.camera_id, image_id=im.image_id)
    new.frame_id = frame.frame_id
    out.add_image(new)
    if src.frames[im.frame_id].has_pose:
        out.register_frame(frame.frame_id)


def _retriangulate(rec: pycolmap.Reconstruction, point_ids: Sequence[int], cfg: ReconstructionConfig) -> int:
    """Triangulate the points again from the observations they have (linear multi-view, poses fixed);
    a point whose views no longer meet at min_triangulation_angle_deg, or that lands behind a camera or
    off its observations by more than max_reprojection_error_px, is deleted. Returns the deletions."""
    deleted = 0
    min_angle = np.radians(cfg.min_triangulation_angle_deg)
    for pid in point_ids:
        p = rec.points3D[pid]
        mats, rays, centres = [], [], []
        for el in p.track.elements:
            im = rec.image(el.image_id)
            cam = rec.camera(im.camera_id)
            m = np.asarray(im.cam_from_world().matrix())
            xy = np.asarray(im.points2D[el.point2D_idx].xy, np.float64)
            ray = np.r_[np.asarray(cam.cam_from_img(xy[None]), np.float64).reshape(2), 1.0]
            mats.append(m)
            rays.append(ray / np.linalg.norm(ray))
            centres.append(-m[:, :3].T @ m[:, 3])
        x = pycolmap.triangulate_multi_view_point(mats, np.asarray(rays))
        ok = x is not None
        if ok:
            x = np.asarray(x, np.float64).reshape(3)
            d = x - np.asarray(centres)
            d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
            ok = float(np.arccos(np.clip((d @ d.T).min(), -1, 1))) >= min_angle
        if ok:
            errors = []
            for el, m in zip(p.track.elements, mats):
                im = rec.image(el.image_id)
                z = m[2, :3] @ x + m[2, 3]
                uv = rec.camera(im.camera_id).img_from_cam(np.asarray([m[:, :3] @ x + m[:, 3]]))
                errors.append(np.inf if z <= 0 else float(np.linalg.norm(
                    np.asarray(uv).reshape(2) - np.asarray(im.points2D[el.point2D_idx].xy))))
            ok = max(errors) <= cfg.max_reprojection_error_px
        if ok:
            rec.points3D[pid].xyz = x
            rec.points3D[pid].color = np.zeros(3, np.uint8)  # taken again from an image left (below)
        else:
            rec.delete_point3D(pid)
            deleted += 1
    return deleted


def model_without_images(rec: pycolmap.Reconstruction, names: set[str], cfg: ReconstructionConfig,
                         image_paths: dict[str, Path] | None = None) -> tuple[pycolmap.Reconstruction, dict]:
    """A copy of the model without the images `names`: their observations go, the points fewer than
    two images left still see go, and the points that lost observations are triangulated again from
    the rest (their colour taken again from an image left when image_paths has them). Point and image
    ids are kept. Returns (model, summary)."""
    out = pycolmap.Reconstruction()
    keep: set[int] = set()
    for iid in sorted(rec.images):
        im = rec.images[iid]
        if im.name not in names:
            _copy_image(rec, out, im, im.name)
            keep.add(iid)
    touched, dropped = [], 0
    for pid in sorted(rec.points3D):
        p = rec.points3D[pid]
        els = [e for e in p.track.elements if e.image_id in keep]
        if len({e.image_id for e in els}) < 2:
            dropped += 1
            continue
        q = pycolmap.Point3D()
        q.xyz, q.color, q.error, q.track = p.xyz, p.color, p.error, pycolmap.Track(els)
        out.add_point3D_with_id(pid, q)
        if len(els) < p.track.length():
            touched.append(pid)
    failed = _retriangulate(out, touched, cfg)
    out.update_point_3d_errors()
    if image_paths and touched:
        with tempfile.TemporaryDirectory(prefix="pram-colours-") as tmp:
            root = _link_images(Path(tmp), {n: p for n, p in image_paths.items() if n in
                                            {out.images[i].name for i in out.images}})
            observers = {el.image_id for pid in touched if out.exists_point3D(pid)
                         for el in out.points3D[pid].track.elements}
            for iid in sorted(observers):
                out.extract_colors_for_image(iid, str(root))
    return out, {"images_removed": len(rec.images) - len(keep), "points_removed": dropped + failed,
                 "points_retriangulated": len(touched) - failed}


def renamed_model(rec: pycolmap.Reconstruction, rename: Rename) -> pycolmap.Reconstruction:
    """A copy of the model with every image renamed (ids, points and tracks unchanged)."""
    out = pycolmap.Reconstruction()
    for iid in sorted(rec.images):
        _copy_image(rec, out, rec.images[iid], rename(rec.images[iid].name))
    for pid in sorted(rec.points3D):
        p = rec.points3D[pid]
        q = pycolmap.Point3D()
        q.xyz, q.color, q.error, q.track = p.xyz, p.color, p.error, pycolmap.Track(list(p.track.elements))
        out.add_point3D_with_id(pid, q)
    return out


def add_posed_images(rec: pycolmap.Reconstruction, names: Sequence[str], cameras: dict[str, Camera],
                     poses: dict[str, Pose]) -> pycolmap.Reconstruction:
    """A copy of the model with the images added at their known poses (each with its own camera, trivial
    rig and frame; ids after the model's), without points: triangulate_new_images gives them theirs."""
    rec = copy.deepcopy(rec)
    taken = [n for n in names if rec.find_image_with_name(n) is not None]
    if taken:
        raise PramError(f"image {taken[0]} is already in the reference model")
    next_cam = max([0, *rec.cameras, *rec.rigs]) + 1
    next_image = max([0, *rec.images, *rec.frames]) + 1
    for k, n in enumerate(names):
        cam = cameras[n].to_pycolmap(next_cam + k)
        rec.add_camera_with_trivial_rig(cam)
        rec.add_image_with_trivial_frame(pycolmap.Image(name=n, camera_id=cam.camera_id, image_id=next_image + k),
                                         poses[n].to_rigid3d())
    return rec


def new_image_pairs(old: Sequence[str], new: Sequence[str], poses: dict[str, Pose], cfg: PairsConfig
                    ) -> list[tuple[str, str]]:
    """The pairs pram map would make over old + new images (pairs_from_poses) that touch a new image."""
    fresh = set(new)
    return [(a, b) for a, b in pairs_from_poses(list(old) + list(new), poses, cfg.num_neighbors,
                                                cfg.max_view_angle_deg) if a in fresh or b in fresh]


def triangulate_new_images(rec: pycolmap.Reconstruction, features_path: Path, matches_path: Path,
                           pairs: Sequence[tuple[str, str]], out_dir: Path, cfg: ReconstructionConfig,
                           image_paths: dict[str, Path] | None = None) -> tuple[pycolmap.Reconstruction, dict]:
    """New points of the pairs (verified under the model's poses) triangulated into the model, which
    keeps its points (extended by the new observations). Written to out_dir. Returns the model and the
    verification summary (as triangulate_known_poses)."""
    cameras, poses = model_cameras_poses(rec)
    with h5py.File(features_path, "r") as ff:
        missing = [n for n in cameras if n not in ff]
        if missing:
            raise PramError(f"no features for {missing[0]} in {features_path}")
        feats: dict[str, Features] = {n: read_features_group(ff[n]) for n in cameras}
    return triangulate_into(rec, cameras, poses, feats, matches_path, pairs, out_dir, cfg, image_paths,
                            clear_points=False)


# ---------------------------------------------------------------------------------------------
# features.h5 and matches.h5


def copy_features(src: Path, dst: Path, drop: set[str] = frozenset(), rename: Rename = _same) -> int:
    """dst: features.h5 without the images `drop`, the others under rename(name). Returns the images kept."""
    return copy_groups(src, dst, {n: rename(n) for n in list_feature_names(src) if n not in drop},
                       desc="features")


def copy_matches(src: Path, dst: Path, drop: set[str] = frozenset(), rename: Rename = _same) -> int:
    """dst: matches.h5 without the pairs that touch an image of `drop`, the others under their renamed
    images' pair key. Returns the pairs kept."""
    names: dict[str, str] = {}
    with h5py.File(src, "r") as f:
        for key in f:
            a, b = (str(f[key].attrs.get(k, "")) for k in ("name0", "name1"))
            if a not in drop and b not in drop:
                names[key] = pair_key(rename(a), rename(b))

    def edit(new: str, g: h5py.Group) -> None:
        g.attrs["name0"], g.attrs["name1"] = rename(str(g.attrs["name0"])), rename(str(g.attrs["name1"]))

    return copy_groups(src, dst, names, edit, desc="matches")
