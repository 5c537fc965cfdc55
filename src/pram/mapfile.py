"""LandmarkMap: the compact map localization needs (paper Sec. 3.2), stored as WORK/map.h5.

Landmark labels are 1..num_landmarks (0 means "no 3D point" for the recognizer); array index
`l - 1` of the per-landmark arrays belongs to label `l`.

On disk (HDF5, attrs `format` = "pram-landmark-map", `version`, `map_id`, `checksum`): points are stored
grouped by landmark, so a per-point label is not stored, only `landmark_offsets` (L + 1); xyz as
float32 (sub-millimetre at kilometre scale), descriptors in the map's `descriptor_encoding`
(pram.quantization: float16, or int8 / product-quantized codes with their per-map scale / codebooks;
float16 maps are version 1, the others version 2). A map that also keeps the points the pruning
dropped (for the refinement) stores `point_in_vrf`, which points belong to their landmark's VRF, and
is version 3. `load_map` returns the points in that grouped order
with float64 xyz and the descriptors decoded (float16 as stored, else float32). The checksum (SHA-1 of
the stored arrays, codes included) catches damaged files; the map id is a hash of the same stored form.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from . import PramError
from .io_utils import atomic_path
from .quantization import EXTRA_DATASETS, DescriptorRows, check_encoding, decode_descriptors, encode_descriptors

MAP_FORMAT = "pram-landmark-map"
MAP_VERSION = 2  # written for quantized descriptors; float16 maps keep version 1 (older pram reads them)
MAP_VERSION_VRF_FLAGS = 3  # maps with point_in_vrf (an older pram would take every point as a VRF point)
READABLE_VERSIONS = (1, 2, 3)
VRF_PARAMS = 8  # camera params zero padded to this length

# Bytes a hierarchical (retrieval + 2D-2D matching) map holds per item, counted as hloc stores it:
# hloc writes features with as_half=True (float16 keypoints and descriptors, float16 global
# descriptors); NetVLAD is 4096-d; the 3D model keeps xyz float64 and a track of
# (image_id uint32, point2D_idx uint32) per observation (COLMAP's points3D layout without the id,
# colour and error fields, i.e. a lower bound).
HLOC_KEYPOINT_BYTES = 2 * 2
HLOC_DESCRIPTOR_ITEM_BYTES = 2
GLOBAL_DESCRIPTOR_DIM = 4096
GLOBAL_DESCRIPTOR_ITEM_BYTES = 2
POINT_XYZ_BYTES = 3 * 8
TRACK_ELEMENT_BYTES = 2 * 4


@dataclass
class LandmarkMap:
    map_id: str  # unique id (hash of the content)
    feature_name: str  # xfeat | aliked | sift
    descriptor_dim: int  # stored dimension (may be < the extractor's for the ablation; 0 = none)
    scene_names: list[str]  # one per scene of a multi-scene map
    # 3D points
    xyz: np.ndarray  # (P, 3) float64
    # (P, descriptor_dim) float16, or float32 decoded from int8 / pq codes; from load_map(lazy_descriptors=True)
    # a quantization.DescriptorRows over the stored codes, indexed by rows
    descriptors: np.ndarray
    point_landmark: np.ndarray  # (P,) int32, label 1..L
    # landmarks, index l-1 for label l
    landmark_scene: np.ndarray  # (L,) int32, index into scene_names
    vrf_camera_model: list[str]  # (L,) COLMAP model names
    vrf_camera_size: np.ndarray  # (L, 2) int32: width, height
    vrf_camera_params: np.ndarray  # (L, 8) float64, zero padded to the longest model
    vrf_qvec: np.ndarray  # (L, 4) float64, world->camera (w x y z)
    vrf_tvec: np.ndarray  # (L, 3) float64
    covisibility: np.ndarray  # (C, 3) int32 rows (label_a, label_b, count): landmarks seen together
    config: dict = field(default_factory=dict)  # landmark config used to build it
    vrf_image_names: list[str] = field(default_factory=list)  # (L,) name of the image each VRF copies
    # The landmark definition a recognizer is trained for: features, scenes and the label of every
    # labelled reference point. Maps that differ only in pruning or stored descriptors share it, so they
    # share a recognizer. Empty: the map_id stands in.
    landmarks_id: str = ""
    descriptor_encoding: str = "float16"  # how map.h5 stores the descriptors (pram.quantization)
    # the stored arrays of the descriptors (codes + scale / codebooks, in this map's point order), set by
    # encode_map_descriptors and load_map; None: encoded from `descriptors` when saved
    descriptor_store: dict | None = field(default=None, repr=False)
    # (P,) bool: the point is one of its landmark's VRF points (kept by the pruning); the others are only
    # projected in the refinement. None: every point is a VRF point.
    point_in_vrf: np.ndarray | None = None
    # map updates since `pram map` built it (`pram update`: 0, 1, 2, ...); an attribute, outside the id
    revision: int = 0

    @property
    def recognizer_key(self) -> str:
        """What a recognizer checkpoint must have been trained for to be used with this map."""
        return self.landmarks_id or self.map_id

    @property
    def num_landmarks(self) -> int:
        return len(self.landmark_scene)

    @property
    def num_points(self) -> int:
        """Points stored in map.h5 (map_stats points3d_stored): the kept ones and, with
        LandmarkConfig.keep_pruned_for_refinement, the pruned ones the refinement projects too."""
        return len(self.xyz)

    @property
    def num_points_kept(self) -> int:
        """Points kept for landmark-wise matching, in their landmark's VRF (map_stats points3d_kept)."""
        return self.num_points if self.point_in_vrf is None else int(np.count_nonzero(self.point_in_vrf))

    def landmark_points(self, label: int) -> np.ndarray:
        """Indices of the points of landmark `label` (1-based)."""
        return np.nonzero(self.point_landmark == label)[0]

    def vrf_points(self, label: int) -> np.ndarray:
        """Indices of the points of landmark `label` that form its VRF (all of them without flags)."""
        ids = self.landmark_points(label)
        return ids if self.point_in_vrf is None else ids[np.asarray(self.point_in_vrf, bool)[ids]]

    def vrf_camera(self, label: int):
        """pycolmap.Camera of the VRF of landmark `label`."""
        import pycolmap
        i = label - 1
        model = getattr(pycolmap.CameraModelId, self.vrf_camera_model[i])
        w, h = (int(v) for v in self.vrf_camera_size[i])
        n = len(pycolmap.Camera.create_from_model_id(0, model, 1.0, w, h).params)
        cam = pycolmap.Camera(model=model, width=w, height=h, params=self.vrf_camera_params[i, :n])
        return cam


_DATASETS = ("xyz", "descriptors", "landmark_offsets", "landmark_scene", "vrf_camera_model", "vrf_camera_size",
             "vrf_camera_params", "vrf_qvec", "vrf_tvec", "covisibility", "vrf_image_names")


def encode_map_descriptors(m: LandmarkMap, encoding: str, source: np.ndarray | None = None,
                           pq_subvectors: int = 16, seed: int = 0) -> LandmarkMap:
    """Encode the map's descriptors (or `source`, e.g. the float32 ones they came from) for storage and
    replace `m.descriptors` by what a reader of the file decodes, so matching before and after a save
    sees the same values. Sets the map id to the one of the stored form."""
    check_encoding(encoding)
    src = np.asarray(m.descriptors if source is None else source, np.float32).reshape(len(m.xyz), -1)
    m.descriptor_encoding = encoding
    m.descriptor_store = encode_descriptors(src, encoding, pq_subvectors, seed)
    m.descriptors = decode_descriptors(m.descriptor_store, encoding, src.shape[1])
    m.map_id = compute_map_id(m)
    return m


def _datasets(encoding: str, vrf_flags: bool = False) -> tuple[str, ...]:
    return _DATASETS + EXTRA_DATASETS[check_encoding(encoding)] + (("point_in_vrf",) if vrf_flags else ())


def _stored_descriptors(m: LandmarkMap, order: np.ndarray) -> dict[str, np.ndarray]:
    store = m.descriptor_store
    if store is not None:  # a store that no longer decodes to the map's descriptors (edited since) is redone
        dim = np.asarray(m.descriptors).reshape(len(m.xyz), -1).shape[1]
        decoded = decode_descriptors(store, m.descriptor_encoding, dim)
        if decoded.shape != (len(m.xyz), dim) or not np.array_equal(
                decoded, np.asarray(m.descriptors).reshape(len(m.xyz), -1).astype(decoded.dtype)):
            store = None
    if store is None:
        store = encode_descriptors(np.asarray(m.descriptors, np.float32).reshape(len(m.xyz), -1),
                                   m.descriptor_encoding)
    out = {k: np.asarray(v) for k, v in store.items()}
    if len(out["descriptors"]) != len(m.xyz):
        raise PramError(f"the map stores {len(out['descriptors'])} descriptors for {len(m.xyz)} points")
    out["descriptors"] = out["descriptors"][order]
    return out


def _stored_arrays(m: LandmarkMap) -> dict[str, np.ndarray]:
    order = np.argsort(m.point_landmark, kind="stable")
    labels = np.asarray(m.point_landmark)[order]
    L = m.num_landmarks
    if len(labels) and (labels.min() < 1 or labels.max() > L):
        raise PramError(f"map has point labels outside 1..{L}")
    counts = np.bincount(labels, minlength=L + 1)[1:L + 1]
    flags = {}
    if m.point_in_vrf is not None:
        if len(m.point_in_vrf) != len(m.xyz):
            raise PramError(f"the map flags {len(m.point_in_vrf)} points as VRF points for {len(m.xyz)} points")
        flags["point_in_vrf"] = np.asarray(m.point_in_vrf, bool)[order].astype(np.uint8)
    return {
        **flags,
        "xyz": np.asarray(m.xyz, dtype=np.float32)[order],
        **_stored_descriptors(m, order),
        "landmark_offsets": np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        "landmark_scene": np.asarray(m.landmark_scene, dtype=np.int32),
        "vrf_camera_model": np.asarray([s.encode() for s in m.vrf_camera_model], dtype="S32"),
        "vrf_camera_size": np.asarray(m.vrf_camera_size, dtype=np.int32).reshape(L, 2),
        "vrf_camera_params": np.asarray(m.vrf_camera_params, dtype=np.float64).reshape(L, VRF_PARAMS),
        "vrf_qvec": np.asarray(m.vrf_qvec, dtype=np.float64).reshape(L, 4),
        "vrf_tvec": np.asarray(m.vrf_tvec, dtype=np.float64).reshape(L, 3),
        "covisibility": np.asarray(m.covisibility, dtype=np.int32).reshape(-1, 3),
        "vrf_image_names": np.asarray([s.encode() for s in m.vrf_image_names], dtype=h5py.string_dtype()
                                      ) if m.vrf_image_names else np.zeros(0, dtype=h5py.string_dtype()),
    }


def _checksum(arrays: dict[str, np.ndarray], encoding: str = "float16") -> str:
    h = hashlib.sha1()
    if encoding != "float16":  # float16 maps keep the checksum (and id) they had before encodings
        h.update(f"descriptor_encoding={encoding}".encode())
    for k in _datasets(encoding, "point_in_vrf" in arrays):
        a = arrays[k]
        h.update(k.encode())
        if a.dtype.kind == "O":
            for s in a:
                h.update(s if isinstance(s, bytes) else str(s).encode())
                h.update(b"\0")
        else:
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def compute_map_id(m: LandmarkMap) -> str:
    """Content hash (16 hex digits) of what the map file stores."""
    return _checksum(_stored_arrays(m), m.descriptor_encoding)[:16]


def compute_landmarks_id(feature_name: str, scene_labels: dict[str, tuple[np.ndarray, np.ndarray]]) -> str:
    """Hash (16 hex digits) of a landmark definition: feature name + per scene (point3D ids, labels)."""
    h = hashlib.sha1(feature_name.encode())
    for scene in sorted(scene_labels):
        ids, labels = scene_labels[scene]
        order = np.argsort(ids, kind="stable")
        h.update(scene.encode() + b"\0")
        h.update(np.asarray(ids, np.int64)[order].tobytes())
        h.update(np.asarray(labels, np.int64)[order].tobytes())
    return h.hexdigest()[:16]


def save_map(m: LandmarkMap, path: Path | str) -> Path:
    """Write the map atomically. Points are stored grouped by landmark (see the module doc)."""
    path = Path(path)
    arrays = _stored_arrays(m)
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = MAP_FORMAT
            f.attrs["version"] = (MAP_VERSION_VRF_FLAGS if "point_in_vrf" in arrays
                                  else 1 if m.descriptor_encoding == "float16" else MAP_VERSION)
            f.attrs["descriptor_encoding"] = m.descriptor_encoding
            f.attrs["map_id"] = m.map_id
            f.attrs["landmarks_id"] = m.landmarks_id
            f.attrs["feature_name"] = m.feature_name
            f.attrs["descriptor_dim"] = int(m.descriptor_dim)
            f.attrs["scene_names"] = json.dumps(list(m.scene_names))
            f.attrs["config"] = json.dumps(m.config, default=str)
            f.attrs["checksum"] = _checksum(arrays, m.descriptor_encoding)
            f.attrs["revision"] = int(m.revision)
            for k in _datasets(m.descriptor_encoding, "point_in_vrf" in arrays):
                f.create_dataset(k, data=arrays[k])
    return path


def load_map(path: Path | str, lazy_descriptors: bool = False) -> LandmarkMap:
    """Read and validate a map file; any problem raises PramError with one line. lazy_descriptors: the
    map's `descriptors` are a quantization.DescriptorRows over the stored codes (decoded when indexed; what
    a localizer needs, without a decoded copy of every point), else the decoded array."""
    path = Path(path)
    if not path.is_file():
        raise PramError(f"map file not found: {path}")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise PramError(f"{path} is not a readable pram map (not HDF5 or truncated: {str(e).split(';')[0]})") from None
    with f:
        fmt = f.attrs.get("format")
        if isinstance(fmt, bytes):
            fmt = fmt.decode()
        if fmt != MAP_FORMAT:
            raise PramError(f"{path} is not a pram landmark map (format attribute {fmt!r}, "
                            f"expected {MAP_FORMAT!r})")
        version = int(f.attrs.get("version", -1))
        if version not in READABLE_VERSIONS:
            raise PramError(f"{path} has map format version {version}; this pram reads versions "
                            f"{', '.join(map(str, READABLE_VERSIONS))}: rebuild it with `pram map`")
        encoding = f.attrs.get("descriptor_encoding", "float16")
        encoding = encoding.decode() if isinstance(encoding, bytes) else str(encoding)
        try:
            check_encoding(encoding)
        except PramError as e:
            raise PramError(f"{path}: {e} (a newer pram wrote it?)") from None
        expected = _datasets(encoding, version >= MAP_VERSION_VRF_FLAGS)
        missing = [k for k in expected if k not in f]
        if missing:
            raise PramError(f"{path} is an incomplete pram map (missing {', '.join(missing)})")
        try:
            arrays = {k: f[k][()] for k in expected}
            attrs = {k: f.attrs[k] for k in ("map_id", "feature_name", "descriptor_dim", "scene_names", "config",
                                             "checksum")}
            landmarks_id = f.attrs.get("landmarks_id", "")
            revision = int(f.attrs.get("revision", 0))
        except (OSError, KeyError, ValueError) as e:
            raise PramError(f"{path} is a damaged pram map ({e})") from None
    if _checksum(arrays, encoding) != attrs["checksum"]:
        raise PramError(f"{path} is a damaged pram map (checksum mismatch)")
    off = arrays["landmark_offsets"]
    L = len(arrays["landmark_scene"])
    P = len(arrays["xyz"])
    if len(off) != L + 1 or off[0] != 0 or off[-1] != P or np.any(np.diff(off) < 0):
        raise PramError(f"{path} is an inconsistent pram map (landmark offsets do not match {P} points)")
    if "point_in_vrf" in arrays and arrays["point_in_vrf"].shape != (P,):
        raise PramError(f"{path} is an inconsistent pram map ({len(arrays['point_in_vrf'])} VRF flags for {P} points)")
    labels = np.repeat(np.arange(1, L + 1, dtype=np.int32), np.diff(off))
    names = [s.decode() if isinstance(s, bytes) else str(s) for s in arrays["vrf_image_names"]]
    dim = int(attrs["descriptor_dim"])
    store = {k: arrays[k] for k in ("descriptors",) + EXTRA_DATASETS[encoding]}
    if len(store["descriptors"]) != P:
        raise PramError(f"{path} is an inconsistent pram map ({len(store['descriptors'])} descriptors for {P} points)")
    try:
        descriptors = DescriptorRows(store, encoding, dim) if lazy_descriptors else \
            decode_descriptors(store, encoding, dim)
    except PramError as e:
        raise PramError(f"{path} is an inconsistent pram map ({e})") from None
    return LandmarkMap(
        map_id=str(attrs["map_id"]), feature_name=str(attrs["feature_name"]),
        descriptor_dim=dim, scene_names=list(json.loads(attrs["scene_names"])),
        xyz=arrays["xyz"].astype(np.float64), descriptors=descriptors,
        point_landmark=labels, landmark_scene=arrays["landmark_scene"].astype(np.int32),
        vrf_camera_model=[s.decode() for s in arrays["vrf_camera_model"]],
        vrf_camera_size=arrays["vrf_camera_size"], vrf_camera_params=arrays["vrf_camera_params"],
        vrf_qvec=arrays["vrf_qvec"], vrf_tvec=arrays["vrf_tvec"], covisibility=arrays["covisibility"],
        config=json.loads(attrs["config"]), vrf_image_names=names,
        landmarks_id=landmarks_id.decode() if isinstance(landmarks_id, bytes) else str(landmarks_id),
        descriptor_encoding=encoding, descriptor_store=store,
        point_in_vrf=arrays["point_in_vrf"].astype(bool) if "point_in_vrf" in arrays else None, revision=revision)


# ---------------------------------------------------------------------------------------------
# statistics


def map_summary(m: LandmarkMap) -> dict:
    """Counts of a map: landmarks, VRFs, points kept (in the VRFs) and stored, stored points per landmark."""
    per = np.bincount(m.point_landmark, minlength=m.num_landmarks + 1)[1:]
    return {"landmarks": m.num_landmarks, "vrfs": int(len(m.vrf_qvec)), "points3d_kept": m.num_points_kept,
            "points3d_stored": m.num_points,
            "descriptor_dim": m.descriptor_dim, "descriptor_encoding": m.descriptor_encoding,
            "scenes": len(m.scene_names),
            "points_per_landmark_min": int(per.min()) if len(per) else 0,
            "points_per_landmark_median": float(np.median(per)) if len(per) else 0.0,
            "points_per_landmark_max": int(per.max()) if len(per) else 0}


def map_file_bytes(path: Path | str) -> int:
    return os.path.getsize(path)


def hierarchical_map_bytes(num_keypoints: int, num_observations: int, num_points: int, num_images: int,
                           descriptor_dim: int, all_descriptors: bool = False) -> dict:
    """Bytes a hierarchical map of the same reference images holds (see the constants above): every
    reference keypoint (num_keypoints, xy), the local descriptors of the keypoints with a 3D point
    (num_observations; of every keypoint with all_descriptors, as hloc's feature file really keeps
    them), one global descriptor per image, the 3D points with their tracks. Returns the parts and
    their total."""
    if num_observations > num_keypoints:
        raise ValueError(f"{num_observations} observations of 3D points but only {num_keypoints} keypoints")
    keypoints = num_keypoints * HLOC_KEYPOINT_BYTES
    desc = (num_keypoints if all_descriptors else num_observations) * descriptor_dim * HLOC_DESCRIPTOR_ITEM_BYTES
    glob = num_images * GLOBAL_DESCRIPTOR_DIM * GLOBAL_DESCRIPTOR_ITEM_BYTES
    points = num_points * POINT_XYZ_BYTES + num_observations * TRACK_ELEMENT_BYTES
    return {"keypoints": int(keypoints), "local_descriptors": int(desc), "global_descriptors": int(glob),
            "points3d": int(points), "total": int(keypoints + desc + glob + points)}
