"""Stanford 12-Scenes -> posed-image datasets, one per scene (`apt1-kitchen`, ..., `office2-5b`).

Source layout, per scene (e.g. `apt1/kitchen/`):

    data/frame-XXXXXX.color.jpg      1296x968 RGB
    data/frame-XXXXXX.pose.txt       4x4 camera->world, metres; "-inf" rows for frames the tracker lost
    info.txt                         "key = value" lines: m_colorWidth, m_colorHeight,
                                     m_calibrationColorIntrinsic (row-major 4x4 or 3x3)
    split.txt                        "sequence0 [frames=N]  [start=a ; end=b]", one line per sequence

The published split (as used since Valentin et al. 2016 and by DSAC*): the frames of the first line
(sequence0, frames start..end, or the first N frames when only [frames=N] is given) are the test set,
every other frame is for mapping. info.txt and split.txt are looked for in the scene folder and in data/.
Frames whose pose holds inf/NaN are skipped (mapping and queries alike).

With a pseudo ground truth (`pgt=`, `--pgt PATH`: a file, or a folder with `<apt>_<room>_train.txt` /
`_test.txt` as in the SfM pGT of Brachmann et al. 2021), every frame's pose and focal length come from
it (the focal of the 640x480 frame, scaled by the frame's width / 640, principal point at the centre),
and the .pose.txt files are not read.
"""
from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Sequence

import numpy as np

from ... import PramError
from ...geometry import Camera, Pose
from .pgt import PseudoGT, truth_record
from .common import (convert_scenes, image_size, pose_from_cam_to_world, read_matrix4, select_scenes, stride,
                     write_prepared)

logger = logging.getLogger("pram")

SCENES = ("apt1/kitchen", "apt1/living", "apt2/bed", "apt2/kitchen", "apt2/living", "apt2/luke",
          "office1/gates362", "office1/gates381", "office1/lounge", "office1/manolis", "office2/5a", "office2/5b")
PRESET = "12scenes"


def _find_file(scene_dir: Path, name: str) -> Path:
    for p in (scene_dir / name, scene_dir / "data" / name):
        if p.is_file():
            return p
    raise PramError(f"missing 12-Scenes {name} in {scene_dir} (looked in the scene folder and data/)")


def read_info(path: Path) -> Camera:
    """info.txt -> the colour camera (PINHOLE)."""
    entries: dict[str, str] = {}
    for ln in path.read_text().splitlines():
        if "=" in ln:
            k, v = ln.split("=", 1)
            entries[k.strip()] = v.strip()
    key = next((k for k in entries if k.lower() in ("m_calibrationcolorintrinsic", "colorintrinsic")), None)
    if key is None:
        raise PramError(f"{path}: no m_calibrationColorIntrinsic line")
    try:
        vals = [float(x) for x in entries[key].split()]
        w = int(float(entries.get("m_colorWidth", entries.get("colorWidth", "nan"))))
        h = int(float(entries.get("m_colorHeight", entries.get("colorHeight", "nan"))))
    except ValueError:
        raise PramError(f"{path}: malformed m_colorWidth/m_colorHeight/m_calibrationColorIntrinsic") from None
    if len(vals) == 16:
        K = np.array(vals).reshape(4, 4)[:3, :3]
    elif len(vals) == 9:
        K = np.array(vals).reshape(3, 3)
    else:
        raise PramError(f"{path}: m_calibrationColorIntrinsic has {len(vals)} numbers (expected 16 or 9)")
    return Camera("PINHOLE", w, h, np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]]))


def read_split(path: Path) -> list[int]:
    """split.txt -> frame indices of the test set (the first sequence listed)."""
    lines = [ln.strip() for ln in path.read_text().splitlines() if ln.strip()]
    if not lines:
        raise PramError(f"empty 12-Scenes split file: {path}")
    first = lines[0]
    frames = re.search(r"frames\s*=\s*(\d+)", first)
    start = re.search(r"start\s*=\s*(\d+)", first)
    end = re.search(r"end\s*=\s*(\d+)", first)
    if start and end:
        a, b = int(start.group(1)), int(end.group(1))
        if frames and b - a + 1 != int(frames.group(1)):
            logger.warning("%s: [frames=%s] disagrees with [start=%d ; end=%d]; using start..end",
                           path, frames.group(1), a, b)
        return list(range(a, b + 1))
    if frames:
        return list(range(int(frames.group(1))))
    raise PramError(f"{path}:1: expected 'sequence0 [frames=N] [start=a ; end=b]', got {first!r}")


def find_scenes(src: Path) -> dict[str, Path]:
    """Scene folders (those with data/) up to two levels below SRC; named `<apartment>-<room>`."""
    def is_scene(d: Path) -> bool:
        return (d / "data").is_dir()
    src = Path(src)
    if is_scene(src):
        parent = src.resolve().parent.name
        name = src.resolve().name
        known = {s.split("/")[0] for s in SCENES}
        return {f"{parent}-{name}" if parent in known else name: src}
    found = {}
    for d in sorted(src.iterdir()):
        if not d.is_dir():
            continue
        if is_scene(d):
            found[d.name] = d
            continue
        for e in sorted(d.iterdir()):
            if e.is_dir() and is_scene(e):
                found[f"{d.name}-{e.name}"] = e
    return found


def _frame_index(name: str) -> int:
    m = re.match(r"frame-(\d+)\.color\.jpg$", name)
    if not m:
        raise PramError(f"unexpected 12-Scenes frame name {name!r} (expected frame-XXXXXX.color.jpg)")
    return int(m.group(1))


def convert_scene(scene_dir: Path, out: Path, *, link_images: bool = True, mapping_stride: int = 1,
                  query_stride: int = 1, name: str | None = None, pgt: Path | None = None) -> Path:
    scene_dir = Path(scene_dir)
    data = scene_dir / "data"
    if not data.is_dir():
        raise PramError(f"missing 12-Scenes data/ folder in {scene_dir}")
    camera = read_info(_find_file(scene_dir, "info.txt"))
    test_ids = set(read_split(_find_file(scene_dir, "split.txt")))
    name = name or scene_dir.name
    truth = PseudoGT(pgt, name) if pgt is not None else None
    poses: dict[str, Pose] = {}
    cameras: dict[str, Camera] = {}
    mapping, queries = [], []
    skipped = 0
    for img in sorted(data.glob("frame-*.color.jpg"), key=lambda p: _frame_index(p.name)):
        if truth is not None:
            e = truth.entry(img.name, f"data/{img.name}")
            poses[img.name], cameras[img.name] = e.pose, truth.camera(e, camera.width, camera.height)
            (queries if _frame_index(img.name) in test_ids else mapping).append(img.name)
            continue
        pose_file = img.with_name(img.name.replace(".color.jpg", ".pose.txt"))
        if not pose_file.is_file():
            raise PramError(f"missing pose file for {img}: {pose_file}")
        T = read_matrix4(pose_file)
        if T is None:
            skipped += 1
            continue
        poses[img.name], cameras[img.name] = pose_from_cam_to_world(T), camera
        (queries if _frame_index(img.name) in test_ids else mapping).append(img.name)
    if not poses:
        raise PramError(f"no frame-*.color.jpg with a valid pose in {data}")
    first = data / next(iter(poses))
    if image_size(first) != (camera.width, camera.height):
        raise PramError(f"{first} is {'x'.join(map(str, image_size(first)))} but info.txt says "
                        f"{camera.width}x{camera.height}")
    if not queries:
        raise PramError(f"{scene_dir}: the split's test frames are all absent or invalid")
    if skipped:
        logger.info("%s: skipped %d frames with invalid (inf/NaN) poses", scene_dir, skipped)
    mapping, queries = stride(mapping, mapping_stride), stride(queries, query_stride)
    poses = {n: poses[n] for n in mapping + queries}
    truth_text = (f"Poses: world->camera, the {truth.describe()}; cameras: PINHOLE with each frame's pGT focal "
                  "length" if truth is not None else f"Camera: {camera.line()} (info.txt). Poses: world->camera")
    readme = (f"# 12-Scenes {name}\n\nConverted by `pram data prepare 12scenes` from {scene_dir.resolve()}.\n"
              f"Queries: the first sequence of split.txt ({len(test_ids)} frames listed), mapping: the other "
              f"frames; {skipped} frames with invalid poses skipped.\n"
              f"{truth_text}. Units: metres.\n")
    return write_prepared(out, cameras={n: cameras[n] for n in poses}, poses=poses, mapping=mapping, queries=queries,
                          sources={n: data / n for n in poses}, link=link_images, preset=PRESET,
                          source=scene_dir, readme=readme,
                          extra={"benchmark": "12scenes", "scene": name, "skipped_invalid_poses": skipped,
                                 "mapping_stride": mapping_stride, "query_stride": query_stride,
                                 **truth_record(truth, "dataset")})


def convert(src: Path, out: Path, *, scenes: Sequence[str] | None = None, link_images: bool = True,
            mapping_stride: int = 1, query_stride: int = 1, pgt: Path | None = None) -> list[Path]:
    src, out = Path(src), Path(out)
    return convert_scenes(select_scenes(find_scenes(src), scenes, "12-Scenes"), out, src, PRESET, convert_scene,
                          link_images=link_images, mapping_stride=mapping_stride, query_stride=query_stride, pgt=pgt)
