"""features.h5 in hloc's layout, and resumable extraction of a list of images."""
from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Callable, Sequence

import h5py
import numpy as np
from tqdm import tqdm

from .. import PramError
from .base import Extractor, Features

logger = logging.getLogger("pram")


def write_features(f: h5py.File, name: str, feats: Features) -> None:
    if name in f:
        del f[name]
    g = f.create_group(name)
    g.create_dataset("keypoints", data=feats.keypoints.astype(np.float32))
    g.create_dataset("scores", data=feats.scores.astype(np.float32))
    g.create_dataset("descriptors", data=feats.descriptors.astype(np.float32).T)
    g.create_dataset("image_size", data=np.asarray(feats.image_size, dtype=np.int32))


def read_features_group(g: h5py.Group) -> Features:
    return Features(g["keypoints"][()].astype(np.float32), g["scores"][()].astype(np.float32),
                    g["descriptors"][()].T.astype(np.float32), tuple(int(v) for v in g["image_size"][()]))


def read_keypoints_group(g: h5py.Group) -> Features:
    """Keypoints, scores and image size without the descriptors (a (N, 0) array): what triangulation
    and SfM need of every image at once, a few percent of the features' size."""
    kp = g["keypoints"][()].astype(np.float32)
    return Features(kp, g["scores"][()].astype(np.float32), np.zeros((len(kp), 0), np.float32),
                    tuple(int(v) for v in g["image_size"][()]))


def read_features(path: Path | str, name: str) -> Features:
    with h5py.File(path, "r") as f:
        if name not in f:
            raise PramError(f"no features for {name} in {path}")
        return read_features_group(f[name])


def list_feature_names(path: Path | str) -> list[str]:
    names: list[str] = []
    with h5py.File(path, "r") as f:
        def visit(n, obj):
            if isinstance(obj, h5py.Group) and "keypoints" in obj:
                names.append(n)
        f.visititems(visit)
    return names


def source_stamp(path: Path | str) -> str:
    """Size and modification time of an image file: features cached under its name are reused only
    while the file is unchanged."""
    st = Path(path).stat()
    return f"{st.st_size}:{st.st_mtime_ns}"


def stale_names(f: h5py.File, sources: dict[str, Path | str]) -> list[str]:
    """Names in f whose image changed since their features were extracted (or carry no stamp)."""
    out = []
    for n, src in sources.items():
        if n in f and "image_size" in f[n]:
            try:
                stamp = source_stamp(src)
            except OSError:
                continue  # a missing image is reported when it is read
            if f[n].attrs.get("source_stamp") != stamp:
                out.append(n)
    return out


def extract_images(extractor: Extractor, images: Sequence[tuple[str, Callable[[], np.ndarray]]],
                   out_path: Path | str, overwrite: bool = False, desc: str = "features",
                   sources: dict[str, Path | str] | None = None) -> dict:
    """Extract features of (name, loader) pairs into out_path. Images already in the file are skipped,
    so an interrupted run resumes, unless `sources` (name -> image file) shows the file changed since.
    Returns a summary (extracted, skipped, seconds per image, the names extracted again)."""
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    mode = "w" if overwrite or not out_path.exists() else "a"
    try:
        f = h5py.File(out_path, mode)
    except OSError as e:
        raise PramError(f"cannot open feature file {out_path} ({e}); delete it to start again") from None
    with f:
        if f.attrs.get("features", extractor.name) != extractor.name:
            raise PramError(f"{out_path} holds {f.attrs['features']} features, not {extractor.name}")
        f.attrs["features"] = extractor.name
        f.attrs["descriptor_dim"] = extractor.descriptor_dim
        stale = set(stale_names(f, sources or {}))
        if stale:
            logger.info("features: %d images changed since their features were extracted", len(stale))
        todo = [(n, load) for n, load in images if n not in f or "image_size" not in f[n] or n in stale]
        t0 = time.perf_counter()
        for name, load in tqdm(todo, desc=desc, unit="img", disable=not todo):
            stamp = source_stamp(sources[name]) if sources and name in sources else None
            feats = extractor.extract(load())
            write_features(f, name, feats)
            if stamp is not None:
                f[name].attrs["source_stamp"] = stamp
            f.flush()
        dt = time.perf_counter() - t0
    summary = {"extracted": len(todo), "skipped": len(images) - len(todo), "reextracted": sorted(stale),
               "seconds_per_image": dt / len(todo) if todo else 0.0, "seconds": dt}
    logger.info("features: %d extracted, %d already there", summary["extracted"], summary["skipped"])
    return summary


def copy_groups(src: Path | str, dst: Path | str, names: dict[str, str],
                edit: Callable[[str, h5py.Group], None] | None = None, desc: str = "copy") -> int:
    """A new file dst holding the groups `names` (name in src -> name in dst, nested by '/') of src, with
    src's file attributes; edit(new name, group) may change a copied group. Only what is copied is in
    dst: unlike deleting groups in place (HDF5 keeps their bytes in the file), nothing else of src is.
    Returns the number of groups copied."""
    with h5py.File(src, "r") as fs, h5py.File(dst, "w") as fd:
        for k, v in fs.attrs.items():
            fd.attrs[k] = v
        for old, new in tqdm(names.items(), desc=desc, unit="group", leave=False, disable=len(names) < 100):
            parent = new.rpartition("/")[0]
            if parent:
                fd.require_group(parent)
            fs.copy(fs[old], fd, name=new)
            if edit is not None:
                edit(new, fd[new])
    return len(names)
