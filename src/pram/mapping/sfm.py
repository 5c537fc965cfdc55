"""Structure from motion for mapping images without poses: pairs from global retrieval plus sequential
neighbours, two-view verification, then pycolmap's incremental mapper or its global one (GLOMAP;
SfmConfig.mapper, `pram map --mapper`) on the project's own features and matches. The largest model is
kept; the others are reported."""
from __future__ import annotations

import logging
import tempfile
from collections.abc import Sequence
from pathlib import Path

import h5py
import numpy as np
import pycolmap
from tqdm import tqdm

from .. import PramError
from ..config import PramConfig, ReconstructionConfig, SfmConfig
from ..features.base import Features
from ..geometry import Camera
from .reconstruction import (
    _link_images,
    _triangulation_options,
    pair_key,
    pairs_exhaustive,
)

logger = logging.getLogger("pram")

INTRINSICS_GIVEN = "given (--camera / dataset intrinsics), kept fixed"
INTRINSICS_DEFAULT = "unknown: focal length {f:.0f} px (= {k:g} x max(W, H)), refined by the mapper"
MAPPERS = ("incremental", "global")  # SfmConfig.mapper


# pairs ---------------------------------------------------------------------------------------
def pairs_sequential(names: Sequence[str], window: int) -> list[tuple[str, str]]:
    """Each name with the next `window` names in sorted order (frames of a video)."""
    order = sorted(names)
    return [(order[i], order[j]) for i in range(len(order)) for j in range(i + 1, min(i + 1 + window, len(order)))]


def pairs_from_retrieval(names: Sequence[str], features_path: Path, k: int, cfg: PramConfig) -> list[tuple[str, str]]:
    """Each image with its top-k others by VLAD similarity over the images' own local descriptors (in row
    chunks: never an N x N similarity matrix)."""
    from ..retrieval import build_retrieval_index
    if k <= 0 or len(names) < 2:
        return []
    index = build_retrieval_index(features_path, names, cfg.baseline)
    return [(index.names[i], index.names[j]) for i, j in index.top_k_pairs(k)]


def sfm_pairs(names: Sequence[str], features_path: Path, cfg: PramConfig) -> list[tuple[str, str]]:
    """Exhaustive for a few images, else retrieval top-k plus sequential neighbours; each pair once,
    ordered as the names are."""
    names = list(names)
    sc: SfmConfig = cfg.sfm
    if len(names) <= sc.exhaustive_max_images:
        return pairs_exhaustive(names)
    rank = {n: i for i, n in enumerate(names)}
    pairs = set()
    for a, b in pairs_from_retrieval(names, features_path, sc.retrieval_neighbors, cfg) \
            + pairs_sequential(names, sc.sequential_neighbors):
        if a != b:
            pairs.add((a, b) if rank[a] < rank[b] else (b, a))
    return sorted(pairs, key=lambda p: (rank[p[0]], rank[p[1]]))


# intrinsics ----------------------------------------------------------------------------------
def choose_intrinsics(names: Sequence[str], cameras: dict[str, Camera], features: dict[str, Features],
                      cfg: SfmConfig) -> tuple[dict[str, pycolmap.Camera], str]:
    """One pycolmap camera per distinct intrinsics. Known intrinsics (every image has them) are kept;
    otherwise one shared SIMPLE_RADIAL camera with a default focal length, refined by the mapper (all
    images must then have the same size). Returns (name -> camera, a sentence saying which was used)."""
    known = [n for n in names if n in cameras]
    if known and len(known) < len(names):
        missing = [n for n in names if n not in cameras]
        raise PramError(f"{len(missing)} of {len(names)} mapping images have no intrinsics (e.g. {missing[0]}): "
                        f"give them all (--camera) or none")
    out: dict[str, pycolmap.Camera] = {}
    if known:
        by_line: dict[str, pycolmap.Camera] = {}
        for n in names:
            c = cameras[n]
            w, h = features[n].image_size
            if (int(w), int(h)) != (c.width, c.height):
                raise PramError(f"image {n} is {w}x{h} but its camera says {c.width}x{c.height}")
            if c.line() not in by_line:
                pc = c.to_pycolmap(len(by_line) + 1)
                pc.has_prior_focal_length = True
                by_line[c.line()] = pc
            out[n] = by_line[c.line()]
        return out, INTRINSICS_GIVEN
    sizes = sorted({tuple(int(v) for v in features[n].image_size) for n in names})
    if len(sizes) > 1:
        raise PramError(f"the images have different sizes ({', '.join(f'{w}x{h}' for w, h in sizes[:3])}) and no "
                        f"intrinsics: give one camera with --camera, or images of one size")
    w, h = sizes[0]
    f = cfg.default_focal_factor * max(w, h)
    # pycolmap 4.2 renamed Camera.create to create_from_model_id (same arguments); older releases only have create
    create = getattr(pycolmap.Camera, "create_from_model_id", None) or pycolmap.Camera.create
    cam = create(1, pycolmap.CameraModelId.SIMPLE_RADIAL, f, w, h)
    return {n: cam for n in names}, INTRINSICS_DEFAULT.format(f=f, k=cfg.default_focal_factor)


# verification + mapping ----------------------------------------------------------------------
def check_mapper(mapper: str) -> str:
    """SfmConfig.mapper (`--mapper`) is one of MAPPERS; a one-line PramError otherwise."""
    if mapper not in MAPPERS:
        raise PramError(f"sfm.mapper (--mapper) must be one of {', '.join(MAPPERS)}, not {mapper!r}")
    return mapper


def verify_two_view(cam0: pycolmap.Camera, kp0: np.ndarray, cam1: pycolmap.Camera, kp1: np.ndarray,
                    matches: np.ndarray, max_error_px: float) -> pycolmap.TwoViewGeometry:
    """Essential (calibrated) or fundamental matrix RANSAC on the raw matches (keypoints in OpenCV
    pixels)."""
    opts = pycolmap.TwoViewGeometryOptions()
    opts.ransac.max_error = float(max_error_px)
    return pycolmap.estimate_two_view_geometry(
        cam0, np.ascontiguousarray(kp0, np.float64) + 0.5, cam1, np.ascontiguousarray(kp1, np.float64) + 0.5,
        np.ascontiguousarray(matches, np.uint32), opts)


def _incremental_models(database: Path, image_root: Path, out: Path, rc: ReconstructionConfig,
                        refine: bool) -> dict[int, pycolmap.Reconstruction]:
    opts = _triangulation_options(rc)
    opts.ba_refine_focal_length = refine
    opts.ba_refine_extra_params = refine
    opts.ba_refine_principal_point = False
    return pycolmap.incremental_mapping(str(database), str(image_root), str(out), opts)


def _global_options(rc: ReconstructionConfig, sc: SfmConfig, refine: bool,
                    focal_px: float) -> pycolmap.GlobalPipelineOptions:
    """The global mapper's options: the incremental path's match count, triangulation angle, intrinsics
    refinement and reprojection limit (GLOMAP's is on the normalized image plane: px / focal_px, the
    focal length before refinement); the rest GLOMAP's defaults."""
    opts = pycolmap.GlobalPipelineOptions()
    opts.min_num_matches = rc.min_matches
    opts.random_seed = sc.global_seed
    opts.mapper.random_seed = sc.global_seed
    opts.mapper.min_tri_angle_deg = rc.min_triangulation_angle_deg
    opts.mapper.max_normalized_reproj_error = rc.max_reprojection_error_px / focal_px
    ba = opts.mapper.bundle_adjustment
    ba.refine_focal_length = refine
    ba.refine_extra_params = refine
    ba.refine_principal_point = False
    return opts


def _global_models(database: Path, image_root: Path, out: Path, rc: ReconstructionConfig, sc: SfmConfig,
                   refine: bool, focal_px: float) -> dict[int, pycolmap.Reconstruction]:
    opts = _global_options(rc, sc, refine, focal_px)
    out.mkdir(parents=True, exist_ok=True)
    try:
        return pycolmap.global_mapping(str(database), str(image_root), str(out), opts)
    except (RuntimeError, ValueError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise PramError(f"the global mapper failed: {first}") from None


def reconstruct_unposed(names: Sequence[str], cameras: dict[str, Camera], features: dict[str, Features],
                        matches_path: Path, pairs: Sequence[tuple[str, str]], out_dir: Path, cfg: PramConfig,
                        image_paths: dict[str, Path] | None = None) -> tuple[pycolmap.Reconstruction, dict]:
    """Verify the matches, run the mapper of SfmConfig.mapper (incremental or global), write the
    largest model to out_dir. Returns (model, summary: mapper, intrinsics used, verified pairs, sizes of
    the models left out)."""
    rc: ReconstructionConfig = cfg.reconstruction
    sc: SfmConfig = cfg.sfm
    mapper = check_mapper(sc.mapper)
    names = list(names)
    cams, intrinsics = choose_intrinsics(names, cameras, features, sc)
    with tempfile.TemporaryDirectory(prefix="pram-sfm-") as tmp:
        tmp = Path(tmp)
        db = pycolmap.Database.open(str(tmp / "database.db"))
        cam_ids: dict[int, int] = {}
        ids: dict[str, int] = {}
        for n in names:
            c = cams[n]
            if id(c) not in cam_ids:
                cam_ids[id(c)] = db.write_camera(c)
            ids[n] = db.write_image(pycolmap.Image(name=n, camera_id=cam_ids[id(c)]))
            db.write_keypoints(ids[n], features[n].keypoints.astype(np.float32) + 0.5)
        verified = 0
        with h5py.File(matches_path, "r") as fm:
            for a, b in tqdm(pairs, desc="two-view geometry", unit="pair", leave=False):
                m = fm[pair_key(a, b)]["matches"][()].astype(np.uint32)
                if len(m) < rc.min_matches:
                    continue
                tvg = verify_two_view(cams[a], features[a].keypoints, cams[b], features[b].keypoints, m,
                                      sc.two_view_max_error_px)
                if tvg.config in (pycolmap.TwoViewGeometryConfiguration.UNDEFINED,
                                  pycolmap.TwoViewGeometryConfiguration.DEGENERATE) \
                        or len(tvg.inlier_matches) < rc.min_matches:
                    continue
                db.write_matches(ids[a], ids[b], m)
                db.write_two_view_geometry(ids[a], ids[b], tvg)
                verified += 1
        db.close()
        if verified == 0:
            raise PramError(f"the images do not overlap: none of the {len(pairs)} image pairs has "
                            f"{rc.min_matches} geometrically verified matches")
        refine = intrinsics != INTRINSICS_GIVEN or sc.refine_known_intrinsics
        image_root = _link_images(tmp, image_paths or {})
        logger.info("SfM of %d images with the %s mapper (%d verified pairs)", len(names), mapper, verified)
        if mapper == "global":
            focal = float(np.median([c.mean_focal_length() for c in cams.values()]))
            models = _global_models(tmp / "database.db", image_root, tmp / "sparse", rc, sc, refine, focal)
        else:
            models = _incremental_models(tmp / "database.db", image_root, tmp / "sparse", rc, refine)
        sizes = sorted((int(r.num_reg_images()) for r in models.values()), reverse=True)
        if not sizes:
            raise PramError(f"the images do not overlap enough: the {mapper} mapper made no model "
                            f"({verified} of {len(pairs)} pairs verified)")
        need = max(sc.min_registered_images, int(np.ceil(sc.min_registered_share * len(names))))
        if sizes[0] < min(need, len(names)):
            raise PramError(f"the images do not overlap enough: the largest model of the {mapper} mapper "
                            f"registers {sizes[0]} of {len(names)} images "
                            f"({verified} of {len(pairs)} pairs verified)")
        best = max(models.values(), key=lambda r: r.num_reg_images())
        out_dir.mkdir(parents=True, exist_ok=True)
        best.write(str(out_dir))
    registered = {best.images[i].name for i in best.reg_image_ids()}
    if len(sizes) > 1:
        logger.warning("SfM made %d models; kept the largest (%d images), left out models of %s images",
                       len(sizes), sizes[0], sizes[1:])
    summary = {"mapper": mapper, "intrinsics": intrinsics, "pairs_verified": verified, "models": len(sizes),
               "other_models_images": sizes[1:], "unregistered": sorted(set(names) - registered),
               "metric": False}
    if intrinsics != INTRINSICS_GIVEN:
        summary["camera_refined"] = " ".join(f"{v:.4g}" for v in next(iter(best.cameras.values())).params)
    return best, summary
