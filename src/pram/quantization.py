"""Stored forms of the map's point descriptors (issue 18: a smaller map).

Three encodings, chosen by `LandmarkConfig.descriptor_encoding`:
- "float16": the descriptors as float16 (2 B per dimension);
- "int8": per-dimension symmetric scale s_d = max_p |x_pd| / 127, codes round(x / s) in int8
  (1 B per dimension, error at most s_d / 2 per dimension);
- "pq": product quantization trained on the map's own descriptors: the D dimensions are split into M
  sub-vectors, each replaced by the index (uint8) of its nearest of K <= 256 k-means centroids of that
  sub-space (M bytes per point plus an M x K x D/M float16 codebook per map).

`encode_descriptors` returns the arrays that map.h5 stores (names without the "descriptor" prefix:
"descriptors" always holds the codes); `decode_descriptors` turns them back into float32 (P, D).
"""
from __future__ import annotations

import numpy as np

from . import PramError

ENCODINGS = ("float16", "int8", "pq")
INT8_MAX = 127
PQ_MAX_CENTROIDS = 256
# descriptors the codebooks are trained on at most (128 per centroid; faiss asks for 39 and warns above 256)
PQ_MAX_TRAIN = 32_768
NEAREST_BLOCK_ROWS = 16_384  # rows whose distances to the centroids are held at once

# extra datasets each encoding stores beside "descriptors" (the codes)
EXTRA_DATASETS = {"float16": (), "int8": ("descriptor_scale",), "pq": ("descriptor_codebooks",)}


def check_encoding(encoding: str) -> str:
    if encoding not in ENCODINGS:
        raise PramError(f"unknown descriptor encoding {encoding!r}; choose one of {', '.join(ENCODINGS)}")
    return encoding


def encode_int8(desc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(codes int8 (P, D), scale float32 (D,)). A dimension that is zero everywhere gets scale 1."""
    desc = np.asarray(desc, np.float32)
    scale = np.abs(desc).max(axis=0) / INT8_MAX if len(desc) else np.ones(desc.shape[1], np.float32)
    scale = np.where(scale > 0, scale, 1.0).astype(np.float32)
    codes = np.clip(np.rint(desc / scale), -INT8_MAX, INT8_MAX).astype(np.int8)
    return codes, scale


def decode_int8(codes: np.ndarray, scale: np.ndarray) -> np.ndarray:
    return np.asarray(codes, np.float32) * np.asarray(scale, np.float32)[None, :]


def _kmeans(x: np.ndarray, k: int, iterations: int, rng: np.random.Generator) -> np.ndarray:
    """Lloyd's k-means with k-means++ seeding; returns (k, d) float32 centroids."""
    n = len(x)
    centroids = np.empty((k, x.shape[1]), np.float32)
    centroids[0] = x[rng.integers(n)]
    d2 = ((x - centroids[0]) ** 2).sum(1)
    for j in range(1, k):
        total = d2.sum()
        i = rng.choice(n, p=d2 / total) if total > 0 else rng.integers(n)
        centroids[j] = x[i]
        d2 = np.minimum(d2, ((x - centroids[j]) ** 2).sum(1))
    x_sq = (x ** 2).sum(1, keepdims=True)
    for _ in range(iterations):
        assign = _nearest(x, centroids, x_sq)
        sums = np.zeros_like(centroids)
        np.add.at(sums, assign, x)
        counts = np.bincount(assign, minlength=k)
        moved = counts > 0  # an empty cluster keeps its centroid
        new = centroids.copy()
        new[moved] = sums[moved] / counts[moved, None]
        if np.allclose(new, centroids, atol=1e-7):
            centroids = new
            break
        centroids = new
    return centroids


def _nearest(x: np.ndarray, centroids: np.ndarray, x_sq: np.ndarray | None = None) -> np.ndarray:
    """The nearest centroid of each row of x, in blocks of rows: a (P, K) distance matrix for every
    descriptor of a large map at once was ~2 KB a point."""
    x_sq = (x ** 2).sum(1, keepdims=True) if x_sq is None else x_sq
    c_sq = (centroids ** 2).sum(1)[None, :]
    out = np.empty(len(x), np.int64)
    for r0 in range(0, len(x), NEAREST_BLOCK_ROWS):
        rows = slice(r0, r0 + NEAREST_BLOCK_ROWS)
        out[rows] = (x_sq[rows] - 2 * x[rows] @ centroids.T + c_sq).argmin(1)
    return out


def encode_pq(desc: np.ndarray, num_subvectors: int, iterations: int = 25, seed: int = 0,
              max_train: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(codes uint8 (P, M), codebooks float16 (M, K, D / M)), trained on `desc` itself: on all of it up
    to max_train (default PQ_MAX_TRAIN) descriptors, else on a random sample of that many (seeded), and
    every descriptor encoded. k-means costs grow with the points it sees times its iterations, so an
    unbounded training set made the map's encoding grow with the place (issue 33)."""
    desc = np.asarray(desc, np.float32)
    P, D = desc.shape
    M = int(num_subvectors)
    if M < 1 or D % M:
        raise PramError(f"product quantization needs a number of sub-vectors that divides the descriptor "
                        f"dimension {D}, got {M}")
    if P == 0:
        return np.zeros((0, M), np.uint8), np.zeros((M, 1, D // M), np.float16)
    k = min(PQ_MAX_CENTROIDS, P)
    rng = np.random.default_rng(seed)
    sub = desc.reshape(P, M, D // M)
    max_train = PQ_MAX_TRAIN if max_train is None else int(max_train)
    train = sub if P <= max_train else sub[np.sort(rng.choice(P, max_train, replace=False))]
    codebooks = np.empty((M, k, D // M), np.float16)
    codes = np.empty((P, M), np.uint8)
    for j in range(M):
        # codes are chosen against the float16 centroids the file keeps, so decoding is exact
        codebooks[j] = _kmeans(train[:, j], k, iterations, rng).astype(np.float16)
        codes[:, j] = _nearest(sub[:, j], codebooks[j].astype(np.float32))
    return codes, codebooks


def check_pq_codes(codes: np.ndarray, codebooks: np.ndarray) -> None:
    """Every code names one of the codebooks' centroids."""
    if codes.size and codes.max() >= codebooks.shape[1]:
        raise PramError(f"a product-quantization code refers to centroid {codes.max()} of {codebooks.shape[1]}")


def decode_pq(codes: np.ndarray, codebooks: np.ndarray) -> np.ndarray:
    codes = np.asarray(codes, np.int64)
    cb = np.asarray(codebooks, np.float32)
    M = cb.shape[0]
    if codes.ndim != 2 or codes.shape[1] != M:
        raise PramError(f"product-quantized codes of shape {codes.shape} do not fit {M} codebooks")
    check_pq_codes(codes, cb)
    K, d = cb.shape[1], cb.shape[2]
    # one gather from the codebooks laid end to end (a (P, M) fancy index is ~15x slower)
    flat = np.take(cb.reshape(M * K, d), codes + (np.arange(M, dtype=np.int64) * K)[None, :], axis=0)
    return flat.reshape(len(codes), M * d)


def encode_descriptors(desc: np.ndarray, encoding: str, pq_subvectors: int = 16, seed: int = 0
                       ) -> dict[str, np.ndarray]:
    """The stored arrays of (P, D) descriptors under `encoding` (see the module doc). A map without
    descriptors (D = 0) stores an empty (P, 0) code array and empty extras."""
    check_encoding(encoding)
    desc = np.asarray(desc, np.float32)
    if desc.ndim != 2:
        raise PramError(f"descriptors must be a (P, D) array, got shape {desc.shape}")
    P, D = desc.shape
    if encoding == "float16":
        return {"descriptors": desc.astype(np.float16)}
    if D == 0:
        empty = {"int8": ("descriptor_scale", np.zeros(0, np.float32)),
                 "pq": ("descriptor_codebooks", np.zeros((0, 1, 0), np.float16))}[encoding]
        return {"descriptors": np.zeros((P, 0), np.int8 if encoding == "int8" else np.uint8), empty[0]: empty[1]}
    if encoding == "int8":
        codes, scale = encode_int8(desc)
        return {"descriptors": codes, "descriptor_scale": scale}
    codes, codebooks = encode_pq(desc, pq_subvector_count(D, pq_subvectors), seed=seed)
    return {"descriptors": codes, "descriptor_codebooks": codebooks}


def decode_descriptors(arrays: dict[str, np.ndarray], encoding: str, dim: int) -> np.ndarray:
    """float32 (P, dim) descriptors from the stored arrays; float16 maps keep float16 (exact)."""
    check_encoding(encoding)
    codes = np.asarray(arrays["descriptors"])
    P = len(codes)
    if dim == 0:
        return np.zeros((P, 0), np.float16 if encoding == "float16" else np.float32)
    if encoding == "float16":
        if codes.size != P * dim:
            raise PramError(f"float16 descriptors of shape {codes.shape} are not {dim}-d")
        return codes.astype(np.float16).reshape(P, dim)
    if encoding == "int8":
        scale = np.asarray(arrays["descriptor_scale"])
        if codes.ndim != 2 or scale.shape != (codes.shape[1],):
            raise PramError(f"int8 descriptors of shape {codes.shape} do not fit a scale of shape {scale.shape}")
        out = decode_int8(codes, scale)
    else:
        out = decode_pq(codes, arrays["descriptor_codebooks"])
    if out.shape[1] != dim:
        raise PramError(f"decoded descriptors are {out.shape[1]}-d but the map says {dim}-d")
    return out


class DescriptorRows:
    """The stored descriptors of a map, decoded row by row when indexed: `rows[ids]` is float32
    (len(ids), dim), the same rows of decode_descriptors (float16 ones exactly widened). A localizer holds
    the codes (PQ: 16 times smaller than float32 at 64-d), not a decoded copy of every point;
    np.asarray(rows) decodes them all, as decode_descriptors does."""

    def __init__(self, arrays: dict[str, np.ndarray], encoding: str, dim: int):
        self.arrays = {k: np.asarray(v) for k, v in arrays.items()}
        self.encoding = check_encoding(encoding)
        self.dim = int(dim)
        self.shape = (len(self.arrays["descriptors"]), self.dim)
        self.dtype = np.dtype(np.float32)
        # what decoding everything would refuse is refused here, once
        decode_descriptors({**self.arrays, "descriptors": self.arrays["descriptors"][:1]}, encoding, dim)
        if encoding == "pq":
            check_pq_codes(self.arrays["descriptors"], self.arrays["descriptor_codebooks"])

    ndim = 2

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, rows) -> np.ndarray:
        return decode_descriptors({**self.arrays, "descriptors": self.arrays["descriptors"][rows]},
                                  self.encoding, self.dim).astype(np.float32, copy=False)

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        out = decode_descriptors(self.arrays, self.encoding, self.dim)
        return out if dtype is None else out.astype(dtype, copy=False)

    @property
    def nbytes(self) -> int:
        return int(sum(v.nbytes for v in self.arrays.values()))


def descriptor_rows(descriptors, num_points: int):
    """(P, D)-indexable descriptors: DescriptorRows as they are, an array as float32 (P, D)."""
    if isinstance(descriptors, DescriptorRows):
        return descriptors
    return np.asarray(descriptors, np.float32).reshape(num_points, -1)


def pq_subvector_count(dim: int, requested: int = 16) -> int:
    """The largest sub-vector count up to `requested` that divides `dim` (64 / 128-d: 16; 40-d: 10)."""
    return max(m for m in range(1, max(1, min(int(requested), int(dim))) + 1) if dim % m == 0)


def stored_bytes_per_point(encoding: str, dim: int, pq_subvectors: int = 16) -> int:
    """Bytes of one point's stored descriptor (without the per-map scale or codebooks)."""
    check_encoding(encoding)
    if dim == 0:
        return 0
    return {"float16": 2 * dim, "int8": dim, "pq": pq_subvector_count(dim, pq_subvectors)}[encoding]
