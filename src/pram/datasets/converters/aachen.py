"""Aachen Day-Night v1.1 -> one posed-image dataset, and its benchmark submission format.

Source layout (as distributed; the folder names are searched for, so a flatter copy works too):

    images_upright/db/*.jpg, images_upright/sequences/...    database (mapping) images
    images_upright/query/{day,night}/...                      query images
    3D-models/aachen_v_1_1/{cameras,images,points3D}.{bin,txt}   reference model (COLMAP), or
    3D-models/aachen_cvpr2018_db.nvm                          the v1.0 reference model (NVM)
    queries/day_time_queries_with_intrinsics.txt              "name SIMPLE_RADIAL w h f cx cy k"
    queries/night_time_queries_with_intrinsics.txt

The mapping images are those of the reference model, with its poses and intrinsics (the COLMAP model
is preferred when both are present). The queries have no public GT: `pram evaluate` cannot score them;
`write_submission` writes the poses in the format of the online benchmark (visuallocalization.net).
"""
from __future__ import annotations

import logging
from pathlib import Path, PurePosixPath
from typing import Mapping, Sequence

from ... import PramError
from ...geometry import Camera, Pose
from ...io_utils import atomic_path
from ..layout import read_queries_with_intrinsics
from .common import image_size, write_prepared
from .nvm import colmap_camera_from_nvm, read_nvm

logger = logging.getLogger("pram")

PRESET = "aachen"
QUERY_LISTS = ("day_time_queries_with_intrinsics.txt", "night_time_queries_with_intrinsics.txt")
NVM_NAME = "aachen_cvpr2018_db.nvm"
COLMAP_DIR = "aachen_v_1_1"


def _search(src: Path, name: str, want_dir: bool = False) -> Path | None:
    """`name` directly in SRC, one of its usual subfolders, or anywhere up to three levels down."""
    for sub in ("", "queries", "3D-models", "3D-models/aachen_v_1_1", "images"):
        p = src / sub / name
        if (p.is_dir() if want_dir else p.is_file()):
            return p
    for depth in ("*/", "*/*/", "*/*/*/"):
        for p in sorted(src.glob(depth + name)):
            if p.is_dir() if want_dir else p.is_file():
                return p
    return None


def _colmap_model_dir(src: Path) -> Path | None:
    d = _search(src, COLMAP_DIR, want_dir=True)
    if d is not None:
        for sub in (d, d / "sparse", d / "0"):
            if any((sub / f"images.{e}").is_file() for e in ("bin", "txt")):
                return sub
    return None


def read_reference(src: Path, reference: Path | None = None) -> tuple[str, Path, dict[str, Camera] | None,
                                                                      dict[str, Pose], dict[str, tuple]]:
    """-> (kind, path, cameras or None (NVM: sizes still unknown), poses, NVM intrinsics by name)."""
    if reference is None:
        reference = _colmap_model_dir(src) or _search(src, NVM_NAME)
        if reference is None:
            raise PramError(f"no Aachen reference model in {src}: expected 3D-models/{COLMAP_DIR}/ "
                            f"(COLMAP) or 3D-models/{NVM_NAME}")
    reference = Path(reference)
    if reference.suffix == ".nvm":
        model = read_nvm(reference, read_points=False)
        poses = {c.name: c.pose for c in model.cameras}
        return "nvm", reference, None, poses, {c.name: (c.focal, c.k) for c in model.cameras}
    import pycolmap
    try:
        rec = pycolmap.Reconstruction(str(reference))
    except Exception as e:  # pycolmap raises plain RuntimeError/ValueError
        raise PramError(f"cannot read the COLMAP model {reference}: {str(e).splitlines()[0] if str(e) else e}") \
            from None
    cameras, poses = {}, {}
    for im in rec.images.values():
        if not im.has_pose:
            continue
        cameras[im.name] = Camera.from_pycolmap(rec.cameras[im.camera_id])
        poses[im.name] = Pose.from_rigid3d(im.cam_from_world())
    if not poses:
        raise PramError(f"the COLMAP model {reference} holds no posed image")
    return "colmap", reference, cameras, poses, {}


def _image_root(src: Path, name: str) -> Path:
    for root in (src / "images_upright", src / "images" / "images_upright", src / "images", src):
        if (root / name).is_file():
            return root
    raise PramError(f"Aachen image {name} not found under {src} (looked in images_upright/, images/, .)")


def convert(src: Path, out: Path, *, scenes: Sequence[str] | None = None, link_images: bool = True,
            reference: Path | None = None, mapping_stride: int = 1, query_stride: int = 1) -> list[Path]:
    src, out = Path(src), Path(out)
    if scenes:
        raise PramError("Aachen Day-Night is a single scene: --scenes does not apply")
    if mapping_stride != 1 or query_stride != 1:
        raise PramError("Aachen Day-Night: strides are not supported (the reference model and the benchmark "
                        "need every image)")
    lists = [_search(src, n) for n in QUERY_LISTS]
    if all(p is None for p in lists):
        raise PramError(f"no Aachen query list in {src}: expected queries/{QUERY_LISTS[0]} and {QUERY_LISTS[1]}")
    for n, p in zip(QUERY_LISTS, lists):
        if p is None:
            logger.warning("Aachen: %s not found; preparing without those queries", n)
    qcams: dict[str, Camera] = {}
    counts = {}
    for n, p in zip(QUERY_LISTS, lists):
        if p is not None:
            cams = read_queries_with_intrinsics(p)
            counts[n.split("_")[0]] = len(cams)
            qcams.update(cams)
    kind, ref_path, cameras, poses, nvm_intr = read_reference(src, reference)
    mapping = sorted(poses)
    both = set(mapping) & set(qcams)
    if both:
        raise PramError(f"Aachen: images in both the reference model and the query lists, e.g. {sorted(both)[0]}")
    root = _image_root(src, mapping[0])
    if cameras is None:  # NVM: image sizes from the files, principal point at the centre
        cameras = {}
        for n in mapping:
            w, h = image_size(root / n)
            f, k = nvm_intr[n]
            cameras[n] = colmap_camera_from_nvm(f, k, w, h)[0]
    queries = sorted(qcams)
    cameras = {**cameras, **qcams}
    sources = {n: root / n for n in mapping + queries}
    readme = (f"# Aachen Day-Night v1.1\n\nConverted by `pram data prepare aachen` from {src.resolve()}.\n"
              f"Mapping: the {len(mapping)} images of the reference model {ref_path.name} ({kind}), with its poses "
              f"and intrinsics. Queries: {', '.join(f'{v} {k}' for k, v in counts.items())}, no public GT: submit "
              "the poses (pram.datasets.converters.aachen.write_submission) to the online benchmark.\n")
    return [write_prepared(out, cameras=cameras, poses=poses, mapping=mapping, queries=queries, sources=sources,
                           link=link_images, preset=PRESET, source=src, readme=readme,
                           extra={"benchmark": "aachen", "reference": str(ref_path.resolve()),
                                  "reference_kind": kind, "queries_by_list": counts})]


def write_submission(poses: Mapping[str, Pose], path: Path | str) -> Path:
    """Poses in the Aachen benchmark format: `basename qw qx qy qz tx ty tz` (world->camera), one a line."""
    path = Path(path)
    lines, seen = [], {}
    for name, pose in poses.items():
        base = PurePosixPath(name.replace("\\", "/")).name
        if base in seen:
            raise PramError(f"two queries with the same file name {base}: {seen[base]} and {name}")
        seen[base] = name
        vals = [*pose.qvec, *pose.t]
        lines.append(base + " " + " ".join(f"{v:.10f}" for v in vals))
    with atomic_path(path) as tmp:
        tmp.write_text("".join(ln + "\n" for ln in lines))
    return path


def submission_from_poses_file(poses_file: Path | str, out: Path | str) -> Path:
    """POSES.txt written by `pram localize` -> the Aachen submission file."""
    from ...posefile import read_poses
    return write_submission(read_poses(poses_file), out)
