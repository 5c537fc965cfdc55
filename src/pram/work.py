"""The WORK folder: every file a pram stage reads or writes there, and WORK/datasets.json.

No other module spells a WORK file name: they ask a `WorkDir` for the path.

    dataset/                 a plain image folder or an imported COLMAP model as a dataset
    scene/                   the dataset `pram demo` generates
    datasets.json            which datasets, scenes, features and configuration the WORK was built from
    features.h5, matches.h5  local features of the mapping images and their verified matches
    sfm/ or sfm/<scene>/     reference COLMAP model(s): one scene uses sfm/, several sfm/<scene>/
    map.h5                   the landmark map (pram.mapfile); map_stats.json, map_summary.json
    point_labels.h5          landmark of every labelled 3D point (training labels, pruned points too)
    recognizer.pt            the best recognizer; recognizer_last.pt the latest (resume)
    recognizer_views.h5      augmented training views, extracted once
    .update/                 a map update in progress (`pram update`): staged files and, once complete,
                             the journal of their renames into WORK
    poses.txt, metrics.json, report.html                     `pram run`
    retrieval.h5, poses_hierarchical.txt, metrics_hierarchical.json   `pram baseline`
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

from . import PramError
from .io_utils import read_json, write_json


@dataclass
class WorkInfo:
    """WORK/datasets.json: which datasets a WORK folder was built from."""
    datasets: list[str]
    scenes: list[str]
    features: str
    matcher: str
    config: dict = field(default_factory=dict)
    metric: bool = True  # False for an SfM map (arbitrary scale) until aligned or scaled
    # datasets `pram update --add ... --into SCENE` added to a scene: {"dataset": folder, "scene": name}
    additions: list[dict] = field(default_factory=list)


class WorkDir:
    """A WORK folder. Opened once, by the CLI or an API entry point (`WorkDir.of`), and passed down."""

    def __init__(self, root: Path | str):
        self.root = Path(root)

    @classmethod
    def of(cls, work: "WorkDir | Path | str") -> "WorkDir":
        """The WorkDir itself, or one opened on a path (for API entry points that take either)."""
        return work if isinstance(work, WorkDir) else cls(work)

    def __repr__(self) -> str:
        return f"WorkDir({str(self.root)!r})"

    # files -------------------------------------------------------------------------------------
    @property
    def datasets_json(self) -> Path:
        return self.root / "datasets.json"

    @property
    def own_dataset(self) -> Path:
        """The dataset made from a plain image folder or an imported COLMAP model (pram.datasets.own)."""
        return self.root / "dataset"

    @property
    def demo_scene(self) -> Path:
        """The dataset `pram demo` generates (pram.demo)."""
        return self.root / "scene"

    @property
    def features(self) -> Path:
        return self.root / "features.h5"

    @property
    def matches(self) -> Path:
        return self.root / "matches.h5"

    @property
    def features_partial(self) -> Path:
        return self.root / "features.partial.h5"

    @property
    def matches_partial(self) -> Path:
        return self.root / "matches.partial.h5"

    @property
    def sfm(self) -> Path:
        return self.root / "sfm"

    @property
    def map(self) -> Path:
        return self.root / "map.h5"

    @property
    def map_stats(self) -> Path:
        return self.root / "map_stats.json"

    @property
    def map_summary(self) -> Path:
        return self.root / "map_summary.json"

    @property
    def point_labels(self) -> Path:
        return self.root / "point_labels.h5"

    @property
    def landmarks_html(self) -> Path:
        return self.root / "landmarks.html"

    @property
    def landmarks_png(self) -> Path:
        return self.root / "landmarks_topdown.png"

    @property
    def recognizer(self) -> Path:
        return self.root / "recognizer.pt"

    @property
    def recognizer_last(self) -> Path:
        return self.root / "recognizer_last.pt"

    @property
    def recognizer_views(self) -> Path:
        return self.root / "recognizer_views.h5"

    @property
    def training_curves(self) -> Path:
        return self.root / "training_curves.png"

    @property
    def training_summary(self) -> Path:
        return self.root / "training_summary.json"

    @property
    def poses(self) -> Path:
        return self.root / "poses.txt"

    @property
    def metrics(self) -> Path:
        return self.root / "metrics.json"

    @property
    def report(self) -> Path:
        return self.root / "report.html"

    @property
    def retrieval(self) -> Path:
        return self.root / "retrieval.h5"

    @property
    def poses_hierarchical(self) -> Path:
        return self.root / "poses_hierarchical.txt"

    @property
    def metrics_hierarchical(self) -> Path:
        return self.root / "metrics_hierarchical.json"

    @property
    def update_stage(self) -> Path:
        """Where `pram update` stages the files it replaces (a WORK-shaped folder) and its journal."""
        return self.root / ".update"

    def inputs(self) -> list[Path]:
        """Files of the WORK a command may read (an output must never be one of them)."""
        model_files = [d / n for d in self._model_dirs_on_disk() for n in ("images.bin", "cameras.bin", "points3D.bin")]
        return [self.datasets_json, self.features, self.matches, self.features_partial, self.matches_partial,
                self.map, self.point_labels, self.map_summary, self.recognizer, self.recognizer_last,
                self.recognizer_views, self.training_summary, self.retrieval, *model_files]

    def _model_dirs_on_disk(self) -> list[Path]:
        try:
            return list(self.scene_model_dirs().values())
        except PramError:
            return [self.sfm]

    # reference models --------------------------------------------------------------------------
    def model_dir(self, scene: str, num_scenes: int) -> Path:
        """Reference model folder of a scene: sfm/ for a single-scene WORK, sfm/<scene>/ otherwise."""
        return self.sfm if num_scenes == 1 else self.sfm / scene

    def scene_model_dirs(self) -> dict[str, Path]:
        """scene name -> reference model folder, in datasets.json's order (found on disk when a WORK has
        no datasets.json)."""
        if self.datasets_json.is_file():
            scenes = self.info().scenes
            return {s: self.model_dir(s, len(scenes)) for s in scenes}
        if not self.sfm.is_dir():
            raise PramError(f"no reconstruction in {self.root} (missing sfm/); run `pram map` first")
        if _is_model(self.sfm):
            return {"": self.sfm}
        subs = {d.name: d for d in sorted(self.sfm.iterdir()) if d.is_dir() and _is_model(d)}
        if not subs:
            raise PramError(f"no COLMAP model in {self.sfm}")
        return subs

    def has_models(self) -> bool:
        try:
            return all((d / "images.bin").is_file() for d in self.scene_model_dirs().values())
        except (PramError, ValueError, KeyError, TypeError):
            return False

    def load_scene_models(self) -> dict:
        """scene name -> pycolmap.Reconstruction."""
        import pycolmap
        out = {}
        for scene, d in self.scene_model_dirs().items():
            if not (d / "images.bin").is_file():
                raise PramError(f"missing reference model {d}; run `pram map` again")
            out[scene] = pycolmap.Reconstruction(str(d))
        return out

    # datasets.json -----------------------------------------------------------------------------
    def info(self) -> WorkInfo:
        p = self.datasets_json
        if not p.is_file():
            raise PramError(f"{self.root} is not a pram WORK folder (no datasets.json); run `pram map` first")
        try:
            d = read_json(p)
            return WorkInfo(**{k: d[k] for k in ("datasets", "scenes", "features", "matcher", "config", "metric",
                                                 "additions") if k in d})
        except (ValueError, TypeError, KeyError, AttributeError) as e:
            raise PramError(f"{p} is not a valid pram datasets.json ({type(e).__name__})") from None

    def save_info(self, info: WorkInfo) -> None:
        write_json(self.datasets_json, asdict(info))

    def config(self):
        """The PramConfig the WORK was built with (the defaults where it has none)."""
        from .config import PramConfig
        if not self.datasets_json.is_file():
            return PramConfig()
        return PramConfig.from_dict(self.info().config or {})

    def image_locator(self) -> Callable[[str], Path] | None:
        """Image name (prefixed '<scene>/' in a multi-scene WORK) -> image file of its dataset; None
        when the WORK does not say where its datasets are."""
        if not self.datasets_json.is_file():
            return None
        info = self.info()
        roots = {Path(p).resolve().name: Path(p) for p in info.datasets}
        if not roots:
            return None
        meta = self.datasets_json
        # a scene's own dataset first, then those `pram update --into` added to it
        sources = {scene: [root] for scene, root in roots.items()}
        for a in info.additions:
            sources.setdefault(a["scene"], []).append(Path(a["dataset"]))

        def first(scene: str, rel: str) -> Path:
            paths = [root / "images" / rel for root in sources[scene]]
            return next((p for p in paths if p.is_file()), paths[0])

        def locate(name: str) -> Path:
            if len(roots) == 1:
                return first(next(iter(roots)), name)
            scene, _, rel = name.partition("/")
            if scene not in roots:
                raise PramError(f"image {name}: scene {scene!r} is not in {meta}")
            return first(scene, rel)
        return locate


def _is_model(d: Path) -> bool:
    return any((d / f).is_file() for f in ("images.bin", "images.txt"))
