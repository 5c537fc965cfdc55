"""Cambridge Landmarks -> posed-image datasets, one per scene (KingsCollege, OldHospital, ...).

Source layout, per scene:

    dataset_train.txt, dataset_test.txt   3 header lines, then "seqN/frameXXXXX.png X Y Z W P Q R":
                                          camera centre and world->camera rotation quaternion (W P Q R = w x y z)
    reconstruction.nvm                    the VisualSFM model: focal length and radial distortion per image
    seqN/frameXXXXX.png                   the images (1024x576 as distributed)

GT poses come from dataset_*.txt. Intrinsics come from the NVM (SIMPLE_RADIAL, principal point at the
image centre, distortion converted as documented in `nvm.py`). The NVM was computed on the full-size
1920x1080 video frames while the distributed images are smaller: the scale is found by comparing the
NVM's measurement extent with the actual image size read from the files, and the focal length is
scaled by it. NVM names are matched to the dataset's by `seq/frame` without extension (the NVM says
.jpg where the files are .png). Images absent from the NVM get the median NVM camera (logged).
"""
from __future__ import annotations

import logging
from pathlib import Path, PurePosixPath
from typing import Sequence

import numpy as np

from ... import PramError
from ...geometry import Camera, Pose, qvec_to_rotmat
from .common import convert_scenes, image_size, pose_from_center, select_scenes, stride, write_prepared
from .nvm import NvmModel, colmap_camera_from_nvm, read_nvm

logger = logging.getLogger("pram")

SCENES = ("GreatCourt", "KingsCollege", "OldHospital", "ShopFacade", "StMarysChurch", "Street")
# The paper's five scenes (5,365 reference images); Street is converted only when asked for by name.
PAPER_SCENES = SCENES[:5]
NVM_FRAME_SIZE = (1920, 1080)  # the video frames the Cambridge NVM models were computed on
PRESET = "cambridge"


def read_pose_list(path: Path) -> list[tuple[str, Pose]]:
    """dataset_train.txt / dataset_test.txt -> [(name, world->camera pose)]."""
    if not path.is_file():
        raise PramError(f"missing Cambridge Landmarks list: {path}")
    out = []
    lines = path.read_text().splitlines()
    for i, ln in enumerate(lines, 1):
        p = ln.split()
        if not p:
            continue
        try:
            if len(p) != 8:
                raise ValueError
            vals = np.array([float(x) for x in p[1:]])
        except ValueError:
            if i <= 3:  # "Visual Landmark Dataset V1", "ImageFile, Camera Position [X Y Z W P Q R]", ""
                continue
            raise PramError(f"{path}:{i}: expected 'name X Y Z W P Q R', got {ln.strip()!r}") from None
        if not np.all(np.isfinite(vals)) or np.linalg.norm(vals[3:]) == 0:
            raise PramError(f"{path}:{i}: invalid pose in {ln.strip()!r}")
        out.append((p[0], pose_from_center(qvec_to_rotmat(vals[3:]), vals[:3])))
    if not out:
        raise PramError(f"no image listed in {path}")
    return out


def _key(name: str) -> str:
    """`seq1/frame00001` from any spelling (`./seq1/frame00001.jpg`, `Scene\\seq1\\frame00001.png`)."""
    parts = PurePosixPath(name.replace("\\", "/")).parts[-2:]
    return str(PurePosixPath(*parts).with_suffix(""))


def nvm_scale(extent: np.ndarray | None, width: int, height: int,
              frame_size: tuple[int, int] = NVM_FRAME_SIZE, tol: float = 0.02) -> float:
    """(actual image size) / (size the NVM was computed at), from the NVM's measurement extent.

    Measurements within the actual image: the NVM is at the image resolution (1.0). Beyond it but within
    `frame_size`: the NVM is at `frame_size` (width / frame_size[0]). Without measurements, an image
    already at `frame_size` gives 1.0 and any other image of the same aspect is assumed downscaled."""
    fw, fh = frame_size
    same_aspect = abs(width / height - fw / fh) < tol * fw / fh
    if extent is None:
        if (width, height) == (fw, fh):
            return 1.0
        if same_aspect:
            logger.warning("NVM without measurements: assuming it refers to %dx%d frames", fw, fh)
            return width / fw
        raise PramError(f"cannot tell the NVM's image size for {width}x{height} images (no measurements)")
    ex, ey = float(extent[0]), float(extent[1])
    if ex <= width / 2 * (1 + tol) + 1 and ey <= height / 2 * (1 + tol) + 1:
        return 1.0
    if same_aspect and ex <= fw / 2 * (1 + tol) + 1 and ey <= fh / 2 * (1 + tol) + 1:
        return width / fw
    raise PramError(f"NVM measurements reach ({ex:.0f}, {ey:.0f}) px from the centre, beyond both the "
                    f"{width}x{height} images and {fw}x{fh} frames: cannot tell the NVM's image size")


def find_scenes(src: Path) -> dict[str, Path]:
    src = Path(src)
    if (src / "dataset_train.txt").is_file() or (src / "dataset_test.txt").is_file():
        return {src.resolve().name: src}
    return {d.name: d for d in sorted(src.iterdir())
            if d.is_dir() and ((d / "dataset_train.txt").is_file() or (d / "dataset_test.txt").is_file())}


def scene_cameras(model: NvmModel, names: Sequence[str], scene_dir: Path,
                  frame_size: tuple[int, int] = NVM_FRAME_SIZE) -> tuple[dict[str, Camera], dict[str, float]]:
    """COLMAP cameras for `names` from the NVM, at the resolution of the files; and conversion stats."""
    by_key = {_key(c.name): c for c in model.cameras}
    extents = [c.extent for c in model.cameras if c.extent is not None]
    extent = np.max(extents, axis=0) if extents else None
    cams: dict[str, Camera] = {}
    scales, errors, missing = [], [], []
    fallback = None
    for n in names:
        w, h = image_size(scene_dir / n)
        s = nvm_scale(extent, w, h, frame_size)
        c = by_key.get(_key(n))
        if c is None:
            missing.append(n)
            if fallback is None:
                fallback = (float(np.median([c.focal for c in model.cameras])),
                            float(np.median([c.k for c in model.cameras])))
            focal, k = fallback
        else:
            focal, k = c.focal, c.k
        cams[n], err = colmap_camera_from_nvm(focal, k, w, h, scale=s)
        scales.append(s)
        errors.append(err)
    if missing:
        logger.warning("%s: %d images not in the NVM (e.g. %s): they get the median NVM camera",
                       scene_dir.name, len(missing), missing[0])
    return cams, {"nvm_scale": float(np.median(scales)), "max_distortion_fit_error_px": float(np.max(errors)),
                  "images_without_nvm_camera": len(missing)}


def convert_scene(scene_dir: Path, out: Path, *, link_images: bool = True, mapping_stride: int = 1,
                  query_stride: int = 1, name: str | None = None) -> Path:
    """One scene -> a dataset at OUT (`name`: its folder name in a group, default the scene folder's)."""
    scene_dir = Path(scene_dir)
    train = read_pose_list(scene_dir / "dataset_train.txt")
    test = read_pose_list(scene_dir / "dataset_test.txt")
    nvm_file = scene_dir / "reconstruction.nvm"
    if not nvm_file.is_file():
        raise PramError(f"missing Cambridge Landmarks SfM model (intrinsics): {nvm_file}")
    mapping = stride([n for n, _ in train], mapping_stride)
    queries = stride([n for n, _ in test], query_stride)
    poses = {n: p for n, p in train + test}
    if len(poses) != len(train) + len(test):
        raise PramError(f"{scene_dir}: an image is listed twice in dataset_train.txt / dataset_test.txt")
    poses = {n: poses[n] for n in mapping + queries}
    sources = {n: scene_dir / n for n in poses}
    missing = [p for p in sources.values() if not p.is_file()]
    if missing:
        raise PramError(f"{len(missing)} listed image(s) missing from {scene_dir}, e.g. {missing[0]}")
    model = read_nvm(nvm_file, read_points=True)
    cameras, stats = scene_cameras(model, list(poses), scene_dir)
    readme = (f"# Cambridge Landmarks {scene_dir.name}\n\nConverted by `pram data prepare cambridge` from "
              f"{scene_dir.resolve()}.\nMapping: dataset_train.txt, queries: dataset_test.txt. Poses: world->camera "
              "from the listed camera centres and quaternions. Intrinsics: reconstruction.nvm (SIMPLE_RADIAL/RADIAL, "
              f"principal point at the image centre), focal length scaled by {stats['nvm_scale']:.6g} to the "
              "distributed image size. Units: metres (approximately). Metrics: recall at (25 cm, 2 deg).\n")
    return write_prepared(out, cameras=cameras, poses=poses, mapping=mapping, queries=queries, sources=sources,
                          link=link_images, preset=PRESET, source=scene_dir, readme=readme,
                          extra={"benchmark": "cambridge", "scene": scene_dir.name, **stats,
                                 "mapping_stride": mapping_stride, "query_stride": query_stride})


def convert(src: Path, out: Path, *, scenes: Sequence[str] | None = None, link_images: bool = True,
            mapping_stride: int = 1, query_stride: int = 1) -> list[Path]:
    src, out = Path(src), Path(out)
    found = select_scenes(find_scenes(src), scenes, "Cambridge Landmarks")
    if not scenes and len(found) > 1 and "Street" in found:
        logger.info("Cambridge Landmarks: skipping Street (not among the paper's five scenes; name it to convert it)")
        del found["Street"]
    return convert_scenes(found, out, src, PRESET, convert_scene, link_images=link_images,
                          mapping_stride=mapping_stride, query_stride=query_stride)
