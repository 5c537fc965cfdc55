"""Global image retrieval, VLAD over the local descriptors: the hierarchical baseline's retrieval of
reference images (pram.baseline) and the retrieval pairs of SfM (pram.mapping.sfm).

No pretrained global model is available offline, so the global descriptor is VLAD (Jegou et al. 2010)
built from the map itself: a k-means vocabulary fitted on the reference images' local descriptors
(XFeat 64-d / ALIKED 128-d / SIFT 128-d), hard assignment, per-word residual sums, intra-normalisation
(Arandjelovic & Zisserman 2013), signed power normalisation and a final L2 normalisation. Retrieval is
the top k by cosine similarity over every reference image of the map (all scenes: a hierarchical method
does not know the scene of a query).

WORK/retrieval.h5: `centers` (K, D) float32 (the vocabulary), `descriptors` (N, K*D) float16 (one global
descriptor per reference image, stored at half precision as hloc stores NetVLAD), `names` (N,) and attrs
`signature`, `features`, `power_norm`.
"""
from __future__ import annotations

import hashlib
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import h5py
import numpy as np
from tqdm import tqdm

from . import PramError
from .config import BaselineConfig
from .io_utils import atomic_path

logger = logging.getLogger("pram")

INDEX_FORMAT = "pram-vlad-index"
TOP_K_CHUNK_ENTRIES = 1 << 21  # similarities top_k_pairs holds at once (8 MB of float32)
TOP_K_TIE_TOLERANCE = 1e-5  # float32 BLAS error in a similarity is far below this


def fit_vocabulary(descriptors: np.ndarray, num_words: int, seed: int = 0) -> np.ndarray:
    """k-means (k-means++ initialisation) on local descriptors (M, D) -> centres (K, D) float32."""
    from sklearn.cluster import KMeans
    x = np.asarray(descriptors, np.float32)
    if x.ndim != 2 or len(x) == 0:
        raise PramError("no reference descriptors to build the retrieval vocabulary from")
    k = min(int(num_words), len(x))
    if k < 1:
        raise PramError(f"vocabulary size must be >= 1, got {num_words}")
    km = KMeans(n_clusters=k, n_init=1, max_iter=50, random_state=seed).fit(x)
    return km.cluster_centers_.astype(np.float32)


def vlad(descriptors: np.ndarray, centers: np.ndarray, power_norm: float = 0.5) -> np.ndarray:
    """VLAD of one image's local descriptors (N, D) -> (K*D,) float32, unit L2 norm (zeros if N == 0)."""
    c = np.asarray(centers, np.float32)
    K, D = c.shape
    x = np.asarray(descriptors, np.float32).reshape(-1, D)
    out = np.zeros((K, D), np.float32)
    if len(x):
        # squared distances without the |x|^2 term, which does not change the argmin
        assign = np.argmin(-2.0 * x @ c.T + (c * c).sum(1)[None], axis=1)
        onehot = np.zeros((K, len(x)), np.float32)
        onehot[assign, np.arange(len(x))] = 1.0
        out = onehot @ x - onehot.sum(1, keepdims=True) * c  # residual sums per word
        n = np.linalg.norm(out, axis=1, keepdims=True)
        out = np.divide(out, n, out=np.zeros_like(out), where=n > 0)  # intra-normalisation
    v = out.reshape(-1)
    if power_norm and power_norm != 1.0:
        v = np.sign(v) * np.abs(v) ** power_norm
    n = np.linalg.norm(v)
    return (v / n).astype(np.float32) if n > 0 else v.astype(np.float32)


@dataclass
class RetrievalIndex:
    """The vocabulary and one global descriptor per reference image."""
    names: list[str]
    centers: np.ndarray  # (K, D) float32
    descriptors: np.ndarray  # (N, K*D) float32 in memory (float16 on disk)
    power_norm: float = 0.5
    features: str = ""
    signature: str = ""
    build_s: float = 0.0  # seconds the vocabulary + reference descriptors took to build

    def __len__(self) -> int:
        return len(self.names)

    @property
    def descriptor_dim(self) -> int:
        return int(self.centers.shape[1])

    def global_descriptor(self, local_descriptors: np.ndarray) -> np.ndarray:
        local_descriptors = np.asarray(local_descriptors, np.float32)
        dim = local_descriptors.reshape(len(local_descriptors), -1).shape[1] if local_descriptors.size else None
        if dim is not None and dim != self.descriptor_dim:
            raise PramError(f"query descriptors have dimension {local_descriptors.shape[1]} but the retrieval "
                            f"vocabulary was built from {self.descriptor_dim}-d descriptors")
        return vlad(local_descriptors, self.centers, self.power_norm)

    def query(self, local_descriptors: np.ndarray, k: int) -> list[tuple[str, float]]:
        """Top k reference images by cosine similarity of the global descriptors, best first."""
        g = self.global_descriptor(local_descriptors)
        return self.query_global(g, k)

    def query_global(self, g: np.ndarray, k: int) -> list[tuple[str, float]]:
        if not np.any(g):
            return []
        sim = self.descriptors @ g
        k = min(int(k), len(sim))
        top = np.argpartition(-sim, k - 1)[:k]
        top = top[np.lexsort((top, -sim[top]))]
        return [(self.names[i], float(sim[i])) for i in top]

    def top_k_pairs(self, k: int, rows_per_chunk: int | None = None) -> list[tuple[int, int]]:
        """(i, j): each reference image i with its top k others j by similarity, best first, ties by
        index. Row chunks of (chunk, N) similarities, at most TOP_K_CHUNK_ENTRIES of them (default
        rows_per_chunk): memory O(N), never the N x N matrix."""
        every = np.arange(len(self.names))
        return self.top_k_between(every, every, k, rows_per_chunk)

    def top_k_between(self, rows: Sequence[int] | np.ndarray, columns: Sequence[int] | np.ndarray, k: int,
                      rows_per_chunk: int | None = None) -> list[tuple[int, int]]:
        """(i, j): each image i of `rows` with its top k images j of `columns` (never i itself) by
        similarity, best first, ties by index; chunked as top_k_pairs."""
        rows = np.asarray(rows, np.int64)
        columns = np.unique(np.asarray(columns, np.int64))  # sorted: ties by index stay ties by index
        out: list[tuple[int, int]] = []
        if not len(rows) or not len(columns) or k <= 0:
            return out
        if rows_per_chunk is None:
            rows_per_chunk = max(1, TOP_K_CHUNK_ENTRIES // len(columns))
        # (all of them: the descriptors themselves, no copy of an index that may be large)
        col_desc = self.descriptors if len(columns) == len(self.names) else self.descriptors[columns]
        for r0 in range(0, len(rows), rows_per_chunk):
            block = rows[r0:r0 + rows_per_chunk]
            sim = self.descriptors[block] @ col_desc.T
            # a row's own image, where it is among the columns (sorted: found by bisection), is no candidate
            at = np.minimum(np.searchsorted(columns, block), len(columns) - 1)
            itself = columns[at] == block
            sim[np.nonzero(itself)[0], at[itself]] = -np.inf
            for r, i in enumerate(block):
                s = sim[r]
                kk = min(int(k), len(columns) - int(itself[r]))
                if kk <= 0:
                    continue
                cut = -np.partition(-s, kk - 1)[kk - 1]  # the k-th largest similarity
                # BLAS rounds a dot product by where its column falls in the block, so equal descriptors
                # can differ by an ulp: the candidates near the cut are scored again in float64 and
                # rounded to float32, where equal descriptors tie exactly, then ties go by index
                cand = np.nonzero(s >= cut - TOP_K_TIE_TOLERANCE)[0]
                exact = (col_desc[cand].astype(np.float64) @ self.descriptors[i].astype(np.float64))
                exact = exact.astype(np.float32)  # (i itself is never a candidate: its similarity is -inf)
                top = cand[np.lexsort((cand, -exact))][:kk]
                out.extend((int(i), int(columns[j])) for j in top)
            del sim, s  # (s is a view of it) before the next block is made, or two are held at once
        return out

    def stored_bytes(self) -> dict[str, int]:
        """Bytes of the vocabulary (float32) and the global descriptors (float16), as stored."""
        return {"vocabulary": int(self.centers.size * 4), "global_descriptors": int(self.descriptors.size * 2)}

    def save(self, path: Path | str) -> None:
        with atomic_path(path) as tmp:
            with h5py.File(tmp, "w") as f:
                f.attrs["format"] = INDEX_FORMAT
                f.attrs["signature"] = self.signature
                f.attrs["features"] = self.features
                f.attrs["power_norm"] = float(self.power_norm)
                f.attrs["build_s"] = float(self.build_s)
                f.create_dataset("centers", data=self.centers.astype(np.float32))
                f.create_dataset("descriptors", data=self.descriptors.astype(np.float16))
                f.create_dataset("names", data=np.array(self.names, dtype=object), dtype=h5py.string_dtype())

    @classmethod
    def load(cls, path: Path | str) -> "RetrievalIndex":
        path = Path(path)
        if not path.is_file():
            raise PramError(f"retrieval index not found: {path}")
        try:
            with h5py.File(path, "r") as f:
                if f.attrs.get("format") != INDEX_FORMAT:
                    raise PramError(f"{path} is not a pram retrieval index")
                names = [n.decode() if isinstance(n, bytes) else str(n) for n in f["names"][()]]
                return cls(names, f["centers"][()].astype(np.float32), f["descriptors"][()].astype(np.float32),
                           float(f.attrs["power_norm"]), str(f.attrs["features"]), str(f.attrs["signature"]),
                           float(f.attrs.get("build_s", 0.0)))
        except (OSError, KeyError) as e:
            raise PramError(f"cannot read retrieval index {path} ({e}); delete it to rebuild") from None


def index_signature(features_path: Path | str, names: Sequence[str], cfg: BaselineConfig) -> str:
    """Changes when the reference images, their features or the VLAD settings change."""
    h = hashlib.sha1()
    h.update(repr((cfg.vocabulary_size, cfg.vocabulary_samples, cfg.power_norm, cfg.seed)).encode())
    with h5py.File(features_path, "r") as f:
        h.update(str(f.attrs.get("signature", "")).encode())
        for n in names:
            if n not in f:
                raise PramError(f"no features for reference image {n} in {features_path}")
            h.update(n.encode())
            h.update(str(f[n]["keypoints"].shape).encode())
    return h.hexdigest()[:16]


def build_retrieval_index(features_path: Path | str, names: Sequence[str], cfg: BaselineConfig | None = None
                          ) -> RetrievalIndex:
    """Vocabulary from (a sample of) the reference descriptors, then VLAD of every reference image."""
    cfg = cfg or BaselineConfig()
    t_start = time.perf_counter()
    names = list(names)
    if not names:
        raise PramError("no reference images to build the retrieval index from")
    rng = np.random.default_rng(cfg.seed)
    # two passes over features.h5, one image in memory at a time: a sample for the vocabulary, then VLAD
    with h5py.File(features_path, "r") as f:
        feature_name = str(f.attrs.get("features", ""))
        for n in names:
            if n not in f:
                raise PramError(f"no features for reference image {n} in {features_path}")
        total = sum(int(f[n]["descriptors"].shape[1]) for n in names)
        if total == 0:
            raise PramError("the reference images have no keypoints: cannot build the retrieval vocabulary")
        # the same share of every image, so large images do not dominate the vocabulary
        share = min(1.0, cfg.vocabulary_samples / total)
        parts = []
        for n in names:
            d = f[n]["descriptors"][()].T.astype(np.float32)
            parts.append(d[rng.random(len(d)) < share] if share < 1 else d)
        sample = np.concatenate(parts)
        del parts
        centers = fit_vocabulary(sample, cfg.vocabulary_size, cfg.seed)
        glob = np.empty((len(names), centers.size), np.float32)
        for i, n in enumerate(tqdm(names, desc="vlad", unit="img", leave=False)):
            glob[i] = vlad(f[n]["descriptors"][()].T, centers, cfg.power_norm)
    glob = glob.astype(np.float16).astype(np.float32)  # as stored: a built and a loaded index agree
    logger.info("retrieval: %d reference images, vocabulary of %d words from %d descriptors",
                len(names), len(centers), len(sample))
    return RetrievalIndex(names, centers, glob, cfg.power_norm, feature_name,
                          index_signature(features_path, names, cfg), time.perf_counter() - t_start)


def load_or_build_index(index_path: Path | str, features_path: Path | str, names: Sequence[str],
                        cfg: BaselineConfig | None = None) -> RetrievalIndex:
    """WORK/retrieval.h5 when it was built from these images and settings, else build and save it."""
    cfg = cfg or BaselineConfig()
    index_path = Path(index_path)
    sig = index_signature(features_path, names, cfg)
    if index_path.is_file():
        try:
            idx = RetrievalIndex.load(index_path)
            if idx.signature == sig:
                return idx
            logger.info("retrieval index %s is out of date: rebuilding", index_path)
        except PramError as e:
            logger.warning("%s: rebuilding", e)
    idx = build_retrieval_index(features_path, names, cfg)
    idx.save(index_path)
    return idx
