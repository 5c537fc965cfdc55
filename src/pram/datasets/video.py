"""`pram data from-video`: a video -> a dataset folder (images/frame_NNNNNN.png, mapping.txt,
queries.txt, and queries_with_intrinsics.txt when the camera is known).

Frames are sampled at `fps` (every frame when it is at least the video's rate); a frame is skipped when
it is blurred (variance of the Laplacian below `blur_ratio` x the median over the sampled frames) or a
near-duplicate of the last kept frame (mean absolute grey-level difference below `duplicate_mad`).
Every `query_every`-th kept frame is a query, the others mapping images. The dataset is written into a
temporary folder beside DATASET and renamed onto it only when complete.
"""
from __future__ import annotations

import logging
import os

os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # FFmpeg's own messages; errors are ours, one line
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .. import PramError
from ..geometry import Camera
from ..io_utils import atomic_dir

logger = logging.getLogger("pram")


@dataclass
class VideoConfig:
    fps: float | None = 2.0  # frames sampled per second of video (None: every frame)
    blur_ratio: float = 0.2  # Laplacian variance below this share of the median: blurred (7Scenes
    # frames with visible motion blur sit at 0.3 - 0.5 and still map; a defocused frame is near 0.01)
    duplicate_mad: float = 2.0  # grey levels (0-255): closer to the last kept frame is a duplicate
    query_every: int = 5  # every k-th kept frame is a query (0: no queries)
    max_frames: int = 5000  # decoded frames kept in memory at most
    analysis_width: int = 320  # frames are compared at this width


def _sharpness(grey) -> float:
    import cv2
    return float(cv2.Laplacian(grey, cv2.CV_64F).var())


def _small_grey(frame_bgr, width: int):
    import cv2
    g = cv2.cvtColor(frame_bgr, cv2.COLOR_BGR2GRAY)
    h, w = g.shape
    if w > width:
        g = cv2.resize(g, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)
    return g


def read_video_frames(video: Path, cfg: VideoConfig) -> tuple[list[tuple[int, np.ndarray]], float]:
    """(frame index, BGR frame) of the sampled frames, and the video's frame rate."""
    import cv2
    if not video.is_file():
        raise PramError(f"video not found: {video}")
    if video.stat().st_size == 0:
        raise PramError(f"the video has no frames (empty file): {video}")
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise PramError(f"cannot open the video (unknown format or damaged): {video}")
    try:
        rate = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        step = 1 if not cfg.fps or rate <= 0 or cfg.fps >= rate else rate / cfg.fps
        frames, index, next_pick = [], 0, 0.0
        total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        with tqdm(total=total or None, desc="decoding", unit="frame", leave=False) as bar:
            while len(frames) < cfg.max_frames:
                ok, frame = cap.read()
                if not ok or frame is None:
                    break
                if index >= next_pick - 1e-6:
                    frames.append((index, frame))
                    next_pick += step
                index += 1
                bar.update(1)
    finally:
        cap.release()
    if not frames:
        raise PramError(f"the video has no readable frames: {video}")
    return frames, rate


def select_frames(frames: list[tuple[int, np.ndarray]], cfg: VideoConfig) -> tuple[list[int], dict]:
    """Positions (in `frames`) of the frames kept: neither blurred nor a near-duplicate."""
    greys = [_small_grey(f, cfg.analysis_width) for _, f in frames]
    sharp = np.array([_sharpness(g) for g in greys])
    median = float(np.median(sharp))
    kept, blurred, duplicates, last = [], 0, 0, None
    for i, g in enumerate(greys):
        if median > 0 and sharp[i] < cfg.blur_ratio * median:
            blurred += 1
            continue
        if last is not None and g.shape == last.shape and \
                float(np.mean(np.abs(g.astype(np.int16) - last.astype(np.int16)))) < cfg.duplicate_mad:
            duplicates += 1
            continue
        kept.append(i)
        last = g
    return kept, {"sampled": len(frames), "blurred": blurred, "duplicates": duplicates, "kept": len(kept)}


def dataset_from_video(video: Path | str, out: Path | str, cfg: VideoConfig | None = None,
                       camera: Camera | None = None) -> dict:
    """Write the dataset; returns a summary (frames sampled / blurred / duplicates / kept, mapping,
    queries)."""
    import cv2
    cfg = cfg or VideoConfig()
    video, out = Path(video), Path(out)
    if cfg.query_every < 0:
        raise PramError("--query-every must be 0 (no queries) or more")
    frames, rate = read_video_frames(video, cfg)
    kept, summary = select_frames(frames, cfg)
    if len(kept) < 2:
        raise PramError(f"only {len(kept)} usable frame(s) in {video} (after skipping blurred and repeated "
                        f"frames): a map needs at least 2")
    h, w = frames[kept[0]][1].shape[:2]
    if camera is not None and (camera.width, camera.height) != (w, h):
        raise PramError(f"--camera is {camera.width}x{camera.height} but the video's frames are {w}x{h}")
    names, queries = [], []
    for k, i in enumerate(kept):
        name = f"frame_{frames[i][0]:06d}.png"
        (queries if cfg.query_every and k % cfg.query_every == cfg.query_every - 1 else names).append(name)
    with atomic_dir(out) as tmp:
        (tmp / "images").mkdir()
        for i in tqdm(kept, desc="writing frames", unit="img", leave=False):
            if not cv2.imwrite(str(tmp / "images" / f"frame_{frames[i][0]:06d}.png"), frames[i][1]):
                raise PramError(f"cannot write frames into {out.parent}")
        (tmp / "mapping.txt").write_text("".join(f"{n}\n" for n in names))
        (tmp / "queries.txt").write_text("".join(f"{n}\n" for n in queries))
        if camera is not None:
            (tmp / "queries_with_intrinsics.txt").write_text("".join(f"{n} {camera.line()}\n" for n in queries))
            from .own import MAPPING_INTRINSICS
            (tmp / MAPPING_INTRINSICS).write_text("".join(f"{n} {camera.line()}\n" for n in names))
    summary.update({"video_fps": rate, "mapping": len(names), "queries": len(queries), "size": f"{w}x{h}",
                    "out": str(out)})
    logger.info("from-video: %s", summary)
    return summary
