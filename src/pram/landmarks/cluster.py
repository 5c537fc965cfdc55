"""Landmarks: clustering of the ground-plane projections (paper Sec. 3.1), optionally with the points'
viewing directions (LandmarkConfig.direction_weight), and the `auto` count."""
from __future__ import annotations

import logging
import warnings

import numpy as np
from sklearn.cluster import Birch, KMeans

from .. import PramError
from ..config import LandmarkConfig

logger = logging.getLogger("pram")

# BIRCH first summarises the points into subclusters of radius <= threshold, then merges the
# subclusters (agglomerative, Ward) into the requested number. Aim for this many subclusters per
# landmark so that the merge, not the tree's threshold, shapes the landmarks.
_SUBCLUSTERS_PER_LANDMARK = 10


def _extent_area(xy: np.ndarray) -> float:
    lo, hi = np.percentile(xy, [2, 98], axis=0)
    span = np.maximum(hi - lo, 1e-9)
    return float(span[0] * span[1])


def birch_threshold_for(xy: np.ndarray, num_clusters: int) -> float:
    """A subcluster radius from the scene's ground extent: ~10 subclusters per landmark."""
    return float(np.sqrt(_extent_area(xy) / (np.pi * _SUBCLUSTERS_PER_LANDMARK * max(num_clusters, 1))))


def _compact(labels: np.ndarray) -> np.ndarray:
    _, inv = np.unique(labels, return_inverse=True)
    return inv.astype(np.int64)


def fit_birch_tree(xy: np.ndarray, num_clusters: int, threshold: float | None = None) -> Birch:
    """The BIRCH CF-tree of the points (no global step yet), refined until it has enough subclusters."""
    t = threshold if threshold is not None else birch_threshold_for(xy, num_clusters)
    for _ in range(8):
        birch = Birch(threshold=t, n_clusters=None, branching_factor=50)
        birch.fit(xy)
        if len(birch.subcluster_centers_) >= min(len(xy), 3 * num_clusters) or threshold is not None:
            return birch
        t /= 2
    return birch


def birch_labels(birch: Birch, xy: np.ndarray, num_clusters: int, weighted: bool = True,
                 subclusters: np.ndarray | None = None, groups: np.ndarray | None = None, seed: int = 0
                 ) -> np.ndarray:
    """Global step of a fitted tree into num_clusters clusters; labels 0..K-1 for xy.

    sklearn's global step merges the subcluster centroids with Ward as if each held one point, so a
    sparse outskirt (a few far points spread over several subclusters) becomes a landmark of its own.
    weighted=True runs Ward on the centroids weighted by their point counts instead (each centroid is
    repeated in proportion to its count; repeats merge first at zero cost), which is BIRCH's merge
    criterion on the clustering features (n, linear sum, squared sum) of the subclusters.
    subclusters: each point's subcluster in the fitted tree (tree_subclusters), when known already;
    groups: ward_groups of those subclusters (k-means seed `seed`), when known already."""
    n_sub = len(birch.subcluster_centers_)
    if n_sub < num_clusters:
        logger.warning("BIRCH found only %d subclusters for %d landmarks", n_sub, num_clusters)
    k = min(num_clusters, n_sub)
    if not weighted:
        birch.set_params(n_clusters=k)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # sklearn warns when subclusters < n_clusters; logged above
            birch.partial_fit()  # no data: only the global clustering step
        return _compact(birch.predict(xy))
    from sklearn.cluster import AgglomerativeClustering
    sub = tree_subclusters(birch, xy) if subclusters is None else subclusters
    sizes = np.bincount(sub, minlength=n_sub)
    if groups is None:
        groups = ward_groups(birch.subcluster_centers_, sizes, k, seed)
    n_groups = int(groups.max()) + 1
    weight = np.bincount(groups, weights=sizes, minlength=n_groups)
    centers = np.zeros((n_groups, birch.subcluster_centers_.shape[1]))
    np.add.at(centers, groups, birch.subcluster_centers_ * sizes[:, None])
    centers /= np.maximum(weight, 1e-12)[:, None]
    unit = max(1.0, weight.sum() / _MAX_WARD_POINTS)
    reps = np.where(weight > 0, np.maximum(1, np.round(weight / unit)), 0).astype(np.int64)
    owner = np.repeat(np.arange(n_groups), reps)
    if len(np.unique(owner)) <= k:
        return _compact(groups[sub])
    ward = AgglomerativeClustering(n_clusters=k, linkage="ward").fit(centers[owner])
    group_label = np.zeros(n_groups, dtype=np.int64)
    group_label[owner] = ward.labels_
    return _compact(group_label[groups[sub]])


def tree_subclusters(birch: Birch, xy: np.ndarray) -> np.ndarray:
    """Each point's subcluster in a fitted tree (one pass over the points: the candidate counts of
    `auto` share it, rather than each predicting every point again)."""
    return birch.predict(xy) if birch.n_clusters is None else _nearest(birch.subcluster_centers_, xy)


_MAX_WARD_POINTS = 4000  # weighted centroid repeats (besides one per group) that Ward merges
# Ward's distance matrix is O(n^2) in its input, which holds every group at least once: a tree of more
# subclusters than this (the 2,000-image building with viewing directions: over 30,000, a matrix of
# gigabytes) is first grouped by k-means on its centroids weighted by their points
_MAX_WARD_SUBCLUSTERS = 3000


def ward_groups(centers: np.ndarray, sizes: np.ndarray, num_clusters: int = 1, seed: int = 0) -> np.ndarray:
    """(S,) the group of each subcluster Ward merges: itself while S <= max(_MAX_WARD_SUBCLUSTERS,
    3 x num_clusters), else one of that many groups of weighted k-means, so that Ward's memory stays
    bounded (and a count of landmarks beyond the cap still has three groups each)."""
    n_sub = len(centers)
    n_groups = max(_MAX_WARD_SUBCLUSTERS, 3 * num_clusters)
    if n_sub <= n_groups:
        return np.arange(n_sub, dtype=np.int64)
    km = KMeans(n_clusters=n_groups, n_init=1, max_iter=100, random_state=seed)
    return _compact(km.fit_predict(centers, sample_weight=np.maximum(sizes, 1e-6)))


def _nearest(centers: np.ndarray, xy: np.ndarray) -> np.ndarray:
    from scipy.spatial import cKDTree
    return cKDTree(centers).query(xy, k=1)[1]


def cluster_points(xy: np.ndarray, num_clusters: int, method: str = "birch", birch_threshold: float | None = None,
                   seed: int = 0, weighted: bool = True) -> np.ndarray:
    """Cluster (P, 2) ground-plane points (or (P, 4) with their viewing directions,
    ground.clustering_features) into num_clusters landmarks; returns labels 0..K-1 (K = num_clusters
    unless there are fewer distinct points)."""
    xy = np.asarray(xy, dtype=np.float64)
    if num_clusters < 1:
        raise PramError(f"number of landmarks must be >= 1, got {num_clusters}")
    if len(xy) == 0:
        raise PramError("no 3D points left to cluster into landmarks")
    num_clusters = min(num_clusters, len(np.unique(xy, axis=0)))
    if method == "birch":
        birch = fit_birch_tree(xy, num_clusters, birch_threshold)
        return birch_labels(birch, xy, num_clusters, weighted, seed=seed)
    if method == "kmeans":
        km = KMeans(n_clusters=num_clusters, init="k-means++", n_init=4, random_state=seed)
        return _compact(km.fit_predict(xy))
    raise PramError(f"unknown clustering {method!r}; choose birch or kmeans")


def _candidate_counts(lo: int, hi: int) -> list[int]:
    out, n = [], max(1, lo)
    while n < hi:
        out.append(n)
        n = max(n + 1, int(round(n * 2 ** 0.5)))
    out.append(hi)
    return sorted(set(out))


def image_support(labels: np.ndarray, obs_point: np.ndarray, obs_image: np.ndarray, num_images: int) -> np.ndarray:
    """Per reference image: how many points of its best-observed landmark it observes."""
    K = int(labels.max()) + 1 if len(labels) else 1
    counts = np.bincount(obs_image * K + labels[obs_point], minlength=num_images * K).reshape(num_images, K)
    return counts.max(axis=1)


def choose_num_landmarks(xy: np.ndarray, obs_point: np.ndarray, obs_image: np.ndarray, num_images: int,
                         cfg: LandmarkConfig | None = None) -> tuple[int, np.ndarray, list[dict]]:
    """`--landmarks auto` (docs/landmarks.md): the largest landmark count N (candidates on a sqrt(2)
    grid in [cfg.auto_min_landmarks, cfg.auto_max_landmarks]) for which the share of reference images
    that observe >= cfg.auto_min_support points of a single landmark is still >= cfg.auto_support_share
    x that share for N = 1 (clustering by cfg.clustering, cfg.birch_threshold, cfg.seed, cfg.birch_weighted).

    obs_point / obs_image: one entry per observation (index into xy, index of the image).
    Returns (N, its labels 0..N-1, one record per candidate tried). With BIRCH one CF-tree serves all
    candidates, so finer counts refine coarser ones and the support falls monotonically."""
    cfg = cfg or LandmarkConfig()
    min_support, support_share = cfg.auto_min_support, cfg.auto_support_share
    min_landmarks, max_landmarks = cfg.auto_min_landmarks, cfg.auto_max_landmarks
    method, birch_threshold, seed, weighted = cfg.clustering, cfg.birch_threshold, cfg.seed, cfg.birch_weighted
    P = len(xy)
    hi = max(min_landmarks, min(max_landmarks, P // max(min_support, 1)))
    cands = _candidate_counts(min_landmarks, hi)
    whole = image_support(np.zeros(P, np.int64), obs_point, obs_image, num_images)
    base = float(np.mean(whole >= min_support))
    if base == 0:
        logger.warning("no reference image observes %d points; auto uses %d landmarks", min_support, min_landmarks)
        return min_landmarks, cluster_points(xy, min_landmarks, method, birch_threshold, seed, weighted), []
    tree = fit_birch_tree(xy, cands[-1], birch_threshold) if method == "birch" else None
    subclusters = tree_subclusters(tree, xy) if tree is not None and weighted else None
    groups = (ward_groups(tree.subcluster_centers_, np.bincount(subclusters, minlength=len(tree.subcluster_centers_)),
                          cands[-1], seed) if subclusters is not None else None)
    best, best_labels, trials = cands[0], None, []
    for n in cands:
        if tree is not None:
            labels = birch_labels(tree, xy, n, weighted, subclusters, groups)
        else:
            labels = cluster_points(xy, n, method, seed=seed)
        share = float(np.mean(image_support(labels, obs_point, obs_image, num_images) >= min_support))
        ok = share >= support_share * base
        trials.append({"landmarks": n, "supported_share": share, "ok": ok})
        if ok or best_labels is None:
            best, best_labels = n, labels
        if not ok:
            break  # support only falls as landmarks get finer
    logger.info("auto landmarks: %d (support share %.2f at N=1)", best, base)
    return best, best_labels, trials
