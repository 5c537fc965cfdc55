"""Ordered frame sources for tracking (an image list or a video) and `pram track` end to end."""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Iterator

import numpy as np

from .. import PramError
from ..geometry import Camera, Pose, parse_camera
from ..work import WorkDir

logger = logging.getLogger("pram")

Frame = tuple[str, "Path | np.ndarray", Camera]


def read_frame_list(list_path: Path | str, images_dir: Path | str, camera: Camera | None) -> list[Frame]:
    """Frames in the order of the list: one `name` a line (the image's path relative to images_dir),
    optionally followed by its own intrinsics `MODEL W H PARAMS...`; other lines take `camera`."""
    list_path, images_dir = Path(list_path), Path(images_dir)
    if not list_path.is_file():
        raise PramError(f"frame list not found: {list_path}")
    if not images_dir.is_dir():
        raise PramError(f"image folder not found: {images_dir}")
    frames: list[Frame] = []
    seen: set[str] = set()
    for i, ln in enumerate(list_path.read_text().splitlines(), 1):
        ln = ln.strip()
        if not ln or ln.startswith("#"):
            continue
        name, *rest = ln.split()
        if name in seen:
            raise PramError(f"{list_path}:{i}: frame {name} is listed twice")
        seen.add(name)
        try:
            cam = parse_camera(" ".join(rest)) if rest else camera
        except PramError as e:
            raise PramError(f"{list_path}:{i}: {e}") from None
        if cam is None:
            raise PramError(f"{list_path}:{i}: no intrinsics for {name}: give --camera or 'name MODEL W H PARAMS...'")
        frames.append((name, images_dir / name, cam))
    if not frames:
        raise PramError(f"{list_path} lists no frames")
    missing = [n for n, p, _ in frames if not Path(p).is_file()]
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        raise PramError(f"image not found: {images_dir / missing[0]}{more}")
    return frames


def video_frame_count(path: Path | str) -> int | None:
    import cv2
    cap = cv2.VideoCapture(str(path))
    try:
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else 0
    finally:
        cap.release()
    return n if n > 0 else None


def video_frames(path: Path | str, camera: Camera, step: int = 1, max_frames: int | None = None
                 ) -> Iterator[Frame]:
    """Decode a video with OpenCV: (frame_000000.png, RGB array, camera) for every `step`-th frame (the
    name carries the frame's index in the video). Checked before it returns: a missing or undecodable
    video, one without frames, or intrinsics for another frame size raise PramError."""
    import cv2
    path = Path(path)
    if not path.is_file():
        raise PramError(f"video not found: {path}")
    if step < 1:
        raise PramError("--step must be at least 1")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        cap.release()
        raise PramError(f"cannot open video (not a video or no decoder for it): {path}")
    ok, first = cap.read()
    if not ok or first is None:
        cap.release()
        raise PramError(f"the video has no frames OpenCV can decode: {path}")
    if (int(camera.width), int(camera.height)) != (first.shape[1], first.shape[0]):
        cap.release()
        raise PramError(f"--camera is for {camera.width}x{camera.height} images but the video's frames are "
                        f"{first.shape[1]}x{first.shape[0]}: {path}")
    return _decode(cap, first, camera, step, max_frames)


def _decode(cap, first: np.ndarray, camera: Camera, step: int, max_frames: int | None) -> Iterator[Frame]:
    import cv2
    try:
        index, emitted, bgr = 0, 0, first
        while bgr is not None and (max_frames is None or emitted < max_frames):
            if index % step == 0:
                emitted += 1
                yield f"frame_{index:06d}.png", cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), camera
            ok, bgr = cap.read()
            bgr = bgr if ok else None
            index += 1
    finally:
        cap.release()


def track_to_files(work: WorkDir | Path | str, frames, out: Path | str, stats_path: Path | str | None = None,
                   total: int | None = None, cfg=None, config=None) -> dict:
    """Track the frames with WORK's map, write the poses of the localized frames (POSES.txt) and, with
    stats_path, the statistics (tracking_stats). Returns the statistics. cfg: the TrackerConfig;
    config: the PramConfig of the localizer (None: the WORK's own)."""
    from ..io_utils import write_json
    from ..posefile import write_poses
    from .localizer import Localizer
    from .tracker import Tracker, tracking_stats
    work = WorkDir.of(work)
    if not work.map.is_file():
        raise PramError(f"no map in {work.root} (expected {work.map}): run `pram map` and `pram train` first")
    tracker = Tracker(Localizer.from_work(work, config), cfg)
    result = tracker.track_sequence(frames, total=total)
    stats = tracking_stats(result)
    write_poses(out, {f.name: Pose(f.R, np.asarray(f.t, np.float64).reshape(3)) for f in result if f.success})
    if stats_path is not None:
        write_json(stats_path, stats)
    logger.info("tracked %d frames: %.0f %% tracked, %.0f %% relocalized, %.0f %% lost", stats["num_frames"],
                100 * stats["tracked_share"], 100 * stats["relocalized_share"], 100 * stats["lost_share"])
    return stats
