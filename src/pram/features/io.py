"""features.h5 in hloc's layout, and resumable extraction of a list of images (on an engine)."""
from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import h5py
import numpy as np
from tqdm import tqdm

from .. import PramError
from ..config import FeatureConfig
from ..engine.base import Engine, Stage, local_engine
from ..io_utils import ImageSource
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


class ExtractionStage(Stage):
    """Features of one image: item (name, loader) -> Features. The extractor is made on the worker from
    `config` (`setup`), or is the given instance (which only the local engine can use: a loaded model is
    not sent to workers)."""

    batch_size = 4

    def __init__(self, config: FeatureConfig | None = None, extractor: Extractor | None = None):
        if (config is None) == (extractor is None):
            raise ValueError("give an ExtractionStage either a FeatureConfig or an Extractor")
        self.config, self.extractor = config, extractor

    @property
    def name(self) -> str:
        return self.extractor.name if self.extractor is not None else self.config.name

    @property
    def descriptor_dim(self) -> int:
        if self.extractor is not None:
            return self.extractor.descriptor_dim
        from . import extractor_class
        return extractor_class(self.config.name).descriptor_dim

    def __getstate__(self) -> dict[str, Any]:
        if self.config is None:
            raise PramError(f"a loaded {self.extractor.name} extractor cannot be sent to workers; give the "
                            "extraction its FeatureConfig")
        return {"config": self.config, "extractor": None}

    def setup(self) -> None:
        if self.extractor is None:
            from . import get_extractor
            self.extractor = get_extractor(self.config)

    def run(self, item: tuple[str, Callable[[], np.ndarray]]) -> Features:
        return self.extractor.extract(item[1]())


def extract_images(extractor: Extractor | ExtractionStage, images: Sequence[tuple[str, Callable[[], np.ndarray]]],
                   out_path: Path | str, overwrite: bool = False, desc: str = "features",
                   sources: dict[str, Path | str] | None = None, engine: Engine | None = None) -> dict:
    """Extract features of (name, loader) pairs into out_path, on `engine` (default: in this process).
    A loader is any callable giving the RGB image; an `ImageSource` is shipped to the workers with its
    bytes when the engine ships images. Images already in the file are skipped, so an interrupted run
    resumes, unless `sources` (name -> image file) shows the file changed since. Results are written as
    they arrive. Returns a summary (extracted, skipped, seconds per image, the names extracted again)."""
    stage = extractor if isinstance(extractor, ExtractionStage) else ExtractionStage(extractor=extractor)
    engine = local_engine(engine)
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    mode = "w" if overwrite or not out_path.exists() else "a"
    try:
        f = h5py.File(out_path, mode)
    except OSError as e:
        raise PramError(f"cannot open feature file {out_path} ({e}); delete it to start again") from None
    with f:
        if f.attrs.get("features", stage.name) != stage.name:
            raise PramError(f"{out_path} holds {f.attrs['features']} features, not {stage.name}")
        f.attrs["features"] = stage.name
        f.attrs["descriptor_dim"] = stage.descriptor_dim
        stale = set(stale_names(f, sources or {}))
        if stale:
            logger.info("features: %d images changed since their features were extracted", len(stale))
        todo = [(n, load) for n, load in images if n not in f or "image_size" not in f[n] or n in stale]
        # the stamp before the image is read: a file changed meanwhile is extracted again next time
        stamps = {}
        for n, _ in todo:
            if sources and n in sources:
                try:
                    stamps[n] = source_stamp(sources[n])
                except OSError:
                    pass  # a missing image is reported when it is read
        ship = engine.ship_images

        def items():
            for name, load in todo:
                yield name, (load.shipped() if ship and isinstance(load, ImageSource) else load)

        t0 = time.perf_counter()
        for i, feats in tqdm(engine.map(stage, items(), len(todo)), total=len(todo), desc=desc, unit="img",
                             disable=not todo):
            name = todo[i][0]
            write_features(f, name, feats)
            if name in stamps:
                f[name].attrs["source_stamp"] = stamps[name]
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
