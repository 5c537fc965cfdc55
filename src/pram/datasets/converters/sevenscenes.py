"""Microsoft 7-Scenes -> posed-image datasets, one per scene.

Source layout (each scene's zip and the seq-XX.zip inside it unpacked):

    <scene>/TrainSplit.txt, TestSplit.txt      lines "sequence1", "sequence2", ...
    <scene>/seq-XX/frame-XXXXXX.color.png      640x480 RGB
    <scene>/seq-XX/frame-XXXXXX.pose.txt       4x4 camera->world, metres

Poses: by default the dataset's own KinectFusion poses (the .pose.txt files) with the RGB camera taken as
PINHOLE f = 525, c = (320, 240). With a pseudo ground truth (`pgt=`, `--pgt PATH`: the SfM pGT of
Brachmann et al. 2021 that the recent literature reports against), the poses and each frame's focal
length come from the pGT file(s) instead, and the .pose.txt files are not read.
Image names keep the source's relative path: `seq-01/frame-000000.color.png`.
"""
from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Sequence

import numpy as np

from ... import PramError
from ...geometry import Camera, Pose
from .common import convert_scenes, pose_from_cam_to_world, read_matrix4, select_scenes, stride, write_prepared
from .pgt import PseudoGT, truth_record

logger = logging.getLogger("pram")

SCENES = ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")
CAMERA = Camera("PINHOLE", 640, 480, np.array([525.0, 525.0, 320.0, 240.0]))
PRESET = "7scenes"


def read_split(path: Path) -> list[int]:
    """Sequence numbers listed in TrainSplit.txt / TestSplit.txt ("sequence1" -> 1)."""
    if not path.is_file():
        raise PramError(f"missing 7-Scenes split file: {path}")
    seqs = []
    for i, ln in enumerate(path.read_text().splitlines(), 1):
        ln = ln.strip()
        if not ln:
            continue
        m = re.fullmatch(r"(?:sequence|seq)[-_ ]?0*(\d+)", ln, flags=re.IGNORECASE)
        if not m:
            raise PramError(f"{path}:{i}: expected a line like 'sequence1', got {ln!r}")
        seqs.append(int(m.group(1)))
    if not seqs:
        raise PramError(f"7-Scenes split file lists no sequence: {path}")
    return seqs


def find_scenes(src: Path) -> dict[str, Path]:
    """A scene is a folder with seq-XX folders (or zips) or split files; SRC may be one scene itself."""
    def is_scene(d: Path) -> bool:
        return (d / "TrainSplit.txt").is_file() or (d / "TestSplit.txt").is_file() or any(d.glob("seq-*"))
    if is_scene(src):
        return {src.resolve().name: src}
    return {d.name: d for d in sorted(src.iterdir()) if d.is_dir() and is_scene(d)}


def read_sequence(seq_dir: Path, pgt: PseudoGT | None = None) -> tuple[list[str], dict[str, Pose], dict[str, Camera]]:
    """Frames of one sequence folder: names relative to the scene, their world->camera poses and cameras
    (from the pGT when given, else from the .pose.txt files and the fixed f = 525 camera)."""
    if not seq_dir.is_dir():
        if seq_dir.with_suffix(".zip").is_file():
            raise PramError(f"{seq_dir.with_suffix('.zip')} is still zipped: unpack it in place first")
        raise PramError(f"missing 7-Scenes sequence folder: {seq_dir}")
    names, poses, cameras = [], {}, {}
    skipped = 0
    for img in sorted(seq_dir.glob("frame-*.color.png")):
        name = f"{seq_dir.name}/{img.name}"
        if pgt is not None:
            e = pgt.entry(name)
            names.append(name)
            poses[name], cameras[name] = e.pose, pgt.camera(e)
            continue
        pose_file = img.with_name(img.name.replace(".color.png", ".pose.txt"))
        if not pose_file.is_file():
            raise PramError(f"missing pose file for {img}: {pose_file}")
        T = read_matrix4(pose_file)
        if T is None:
            skipped += 1
            continue
        names.append(name)
        poses[name], cameras[name] = pose_from_cam_to_world(T), CAMERA
    if not names and not skipped:
        raise PramError(f"no frame-*.color.png in {seq_dir}")
    if skipped:
        logger.warning("%s: skipped %d frames with invalid poses", seq_dir, skipped)
    return names, poses, cameras


def convert_scene(scene_dir: Path, out: Path, *, link_images: bool = True, mapping_stride: int = 1,
                  query_stride: int = 1, pgt: Path | None = None, name: str | None = None) -> Path:
    scene_dir = Path(scene_dir)
    name = name or scene_dir.name
    train = read_split(scene_dir / "TrainSplit.txt")
    test = read_split(scene_dir / "TestSplit.txt")
    if set(train) & set(test):
        raise PramError(f"{scene_dir}: sequences {sorted(set(train) & set(test))} are in both splits")
    truth = PseudoGT(pgt, name) if pgt is not None else None
    poses: dict[str, Pose] = {}
    cameras: dict[str, Camera] = {}
    mapping: list[str] = []
    queries: list[str] = []
    for seqs, target, step in ((train, mapping, mapping_stride), (test, queries, query_stride)):
        for s in seqs:
            names, p, c = read_sequence(scene_dir / f"seq-{s:02d}", truth)
            names = stride(names, step)
            target.extend(names)
            poses.update({n: p[n] for n in names})
            cameras.update({n: c[n] for n in names})
    sources = {n: scene_dir / n for n in poses}
    if truth is not None:
        truth_text = (f"Poses: world->camera, the {truth.describe()}; camera: PINHOLE 640x480 with each "
                      "frame's pGT focal length, c=(320, 240).")
    else:
        truth_text = ("Camera: PINHOLE 640x480 f=525 c=(320, 240). Poses: world->camera, from the camera->world "
                      "matrices of the dataset (KinectFusion).")
    readme = (f"# 7-Scenes {name}\n\nConverted by `pram data prepare 7scenes` from {scene_dir.resolve()}.\n"
              f"Mapping: sequences {train} (TrainSplit.txt), queries: sequences {test} (TestSplit.txt)"
              f"{f', every {mapping_stride}th mapping frame' if mapping_stride > 1 else ''}"
              f"{f', every {query_stride}th query frame' if query_stride > 1 else ''}.\n"
              f"{truth_text} Units: metres. Metrics: recall at (5 cm, 5 deg), (2 cm, 2 deg), (1 cm, 1 deg).\n")
    return write_prepared(out, cameras=cameras, poses=poses, mapping=mapping, queries=queries,
                          sources=sources, link=link_images, preset=PRESET, source=scene_dir, readme=readme,
                          extra={"benchmark": "7scenes", "scene": name,
                                 "mapping_stride": mapping_stride, "query_stride": query_stride,
                                 **truth_record(truth, "kinectfusion")})


def convert(src: Path, out: Path, *, scenes: Sequence[str] | None = None, link_images: bool = True,
            mapping_stride: int = 1, query_stride: int = 1, pgt: Path | None = None) -> list[Path]:
    """Every scene (or those named) of a 7-Scenes folder -> OUT/<scene>/; OUT is then one multi-scene map."""
    src, out = Path(src), Path(out)
    return convert_scenes(select_scenes(find_scenes(src), scenes, "7-Scenes"), out, src, PRESET, convert_scene,
                          link_images=link_images, mapping_stride=mapping_stride, query_stride=query_stride, pgt=pgt)
