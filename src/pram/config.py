"""All tunable values of pram, one dataclass per stage.

Defaults are the paper's values (PRAM, Xue et al.) unless a comment says why a CPU-friendly value
was chosen instead. Per-dataset presets at the bottom override a few of them.
"""
from __future__ import annotations

import dataclasses
import difflib
import json
import math
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Sequence, Union

from . import PramError


@dataclass
class RansacConfig:
    """LO-RANSAC of the absolute pose (P3P minimal solver), shared by PRAM and the hierarchical method."""
    threshold_px: float = 12.0
    max_iterations: int = 10000
    seed: int = 0  # -1: random


@dataclass
class FeatureConfig:
    name: str = "xfeat"  # xfeat | aliked | sift
    max_keypoints: int = 4096  # the paper's cap (SFD2, at most 4096)
    # Keypoints per pixel: 640x480 images get 2048 keypoints, 1 MP and larger the cap. Matching cost
    # grows with the square of the count, so small images need not pay for 4096.
    keypoint_density: float | None = 1 / 150
    min_keypoints: int = 1024
    detection_threshold: float | None = None  # None: the extractor's own default
    resize_max: int | None = 1600  # longest image side fed to the extractor (None: native size)


@dataclass
class MatcherConfig:
    name: str | None = None  # None: the extractor's natural partner (lighterglue/lightglue/nn)
    min_score: float = 0.1  # LightGlue filter threshold
    ratio_test: float = 0.8  # nearest-neighbour matcher only
    mutual: bool = True
    # How `pram map` matches the pairs of a scene with known poses: "learned" (the matcher above) or
    # "guided" (pram.mapping.guided: mutual nearest descriptors among the keypoints within
    # guided_epipolar_px of their epipolar lines under the known poses; no network, a fraction of the
    # learned matcher's time a pair). Whether it keeps the map's points and recall is measured by
    # benchmarks/mapping_options.py (docs/architecture.md "Mapping cost"): "learned" stays the default,
    # the "building" preset (large posed places) takes "guided". Scenes without poses (SfM) always use
    # the learned matcher, and so does localization.
    mapping: str = "learned"  # learned | guided
    guided_epipolar_px: float = 4.0  # Sampson distance, as ReconstructionConfig.epipolar_threshold_px
    guided_ratio: float = 0.9  # best / second-best descriptor distance among a keypoint's candidates
    guided_min_similarity: float = 0.5  # cosine similarity of the unit descriptors


@dataclass
class PairsConfig:
    """Which mapping images of a scene with known poses are matched (unposed scenes: SfmConfig)."""
    # "nearest": each image with its num_neighbors nearest cameras whose viewing directions are within
    # max_view_angle_deg. "overlap" (pram.mapping.overlap): the seed_neighbors nearest, matched first
    # for sparse depths, then each image with its max_pairs_per_image best by view overlap (the share
    # of one view's samples the other sees, >= min_overlap), the pair graph connected. Fewer pairs an
    # image than "nearest"; measured by benchmarks/mapping_options.py before it may become the default.
    rule: str = "nearest"  # nearest | overlap
    num_neighbors: int = 10  # co-visible mapping images matched per image ("nearest")
    max_view_angle_deg: float = 60.0  # viewing directions further apart are not paired
    seed_neighbors: int = 3  # "overlap": nearest cameras matched first (they stay pairs)
    max_pairs_per_image: int = 4  # "overlap": best-overlapping images each image adds
    min_overlap: float = 0.3  # "overlap": smaller share of the two views' samples the other sees
    good_angle_deg: float = 3.0  # "overlap": pairs are ranked by overlap x min(1, angle / this); 0: overlap


@dataclass
class ReconstructionConfig:
    epipolar_threshold_px: float = 4.0  # Sampson distance under the known poses
    min_matches: int = 15
    max_reprojection_error_px: float = 4.0
    min_triangulation_angle_deg: float = 1.5


@dataclass
class SfmConfig:
    """Structure from motion for images without poses (pram.mapping.sfm)."""
    exhaustive_max_images: int = 20  # up to this many images every pair is matched
    retrieval_neighbors: int = 10  # else: each image with its top-k by VLAD retrieval ...
    sequential_neighbors: int = 3  # ... and the next k by name (frames of a video sort in order)
    default_focal_factor: float = 1.2  # focal length x max(W, H) when no intrinsics are known
    two_view_max_error_px: float = 4.0  # RANSAC threshold of the two-view verification
    min_registered_share: float = 0.5  # fewer images in the largest model: the images do not overlap
    min_registered_images: int = 3
    refine_known_intrinsics: bool = False  # bundle adjustment keeps given intrinsics fixed
    # "incremental": pycolmap.incremental_mapping (COLMAP's incremental SfM, one image at a time).
    # "global": pycolmap.global_mapping (COLMAP's global SfM, the GLOMAP method: rotation averaging,
    # then all camera positions and points at once, then bundle adjustment), on the same verified pairs.
    mapper: str = "incremental"  # incremental | global (`pram map --mapper`)
    global_seed: int = 0  # the global mapper's random seed (-1: from the clock)
    # `pram update --add` of images without poses (pram.mapping.register): each is registered against
    # the scene's model by its 2D-3D matches (LO-RANSAC within register_max_error_px, COLMAP's default
    # absolute-pose threshold), and left out with fewer than register_min_inliers inliers
    register_min_inliers: int = 50
    register_max_error_px: float = 12.0
    # registration goes in rounds: the images not registered yet against the working model, then every
    # registered one bundle-adjusted (the model's poses fixed) with the points its pairs triangulate into
    # a working copy of the model; the next round registers against those points, so a session that walks
    # beyond the mapped ground registers step by step, and each round refines the poses again
    register_rounds: int = 3
    # after each round every registered image is registered again against the working model without the
    # points it observes itself: a pose that explains fewer than register_consistent_share of the inliers
    # of that competing pose is contradicted by the rest of the model (a repeated room or texture gave it
    # enough inliers) and the image goes back to the unregistered ones (left out if it is after the last)
    register_consistent_share: float = 0.5


@dataclass
class LandmarkConfig:
    filter_neighbors: int = 20  # lambda_n
    filter_threshold: float = 0.2  # lambda_v
    # Not in the paper: a point whose lambda_n-th neighbour is farther than this many times the scene's
    # median of that distance is dropped too (landmarks.filter.distance_outliers: diffuse clouds of
    # wrong points that the scale-free lambda_v test keeps and that became landmarks of 1-80 points,
    # 55 of 93 on the 400-image building). 0: the paper's filter only.
    filter_max_distance_factor: float = 10.0
    num_landmarks: Union[int, str] = 16  # lambda_l per scene; "auto" chooses from the scene
    clustering: str = "birch"  # birch | kmeans
    # Not in the paper: with a weight w > 0 (metres) a point is clustered on its ground-plane position
    # and w times its ground-plane viewing direction (landmarks.ground.clustering_features), so the
    # walls of a room that face each other become different landmarks. A landmark on the ground plane
    # alone is a column: in a room it holds every wall around the camera, and its one VRF sees only the
    # walls in front of it, so a query facing the others finds few matches (the 400-image building,
    # seed 1: 3 queries not localized so, docs/benchmarks.md). 0: the paper's clustering.
    direction_weight: float = 0.0
    birch_threshold: float | None = None  # None: derived from the scene extent
    birch_weighted: bool = True  # global step weights subclusters by their point counts (docs/landmarks.md)
    prune: bool = True
    # lambda_o. The paper's 25 px was set for ~400 SFD2 keypoints per 640x480 image; with XFeat's 2048
    # it prunes 68 % of the 7Scenes points and recall at (5 cm, 5 deg) falls to 0.46. 5 px keeps the map
    # under 10 % of the hierarchical one with recall 0.74 (docs/benchmarks.md, pruning radius table).
    prune_radius_px: float = 5.0
    # lambda_o is taken as given for VGA images (640x480, diagonal 800 px, as 7Scenes); for other sizes it
    # scales with the image diagonal so pruning keeps the same angular density (Strecha, 1536x1024:
    # 11.5 px). None: prune_radius_px at every image size.
    prune_reference_diagonal_px: float | None = 800.0
    # Paper Sec. 3.2: a VRF should observe the major part of its landmark's points. Pruning keeps every
    # point of the VRF, so a larger radius raises that share; per landmark, the radius grows (x1.25
    # steps, up to prune_max_radius_px, scaled like prune_radius_px) until the VRF observes at least
    # this share of the kept points. 0: one radius for all.
    prune_min_vrf_coverage: float = 0.5
    prune_max_radius_px: float = 25.0  # the paper's lambda_o
    # The points the pruning drops stay in the map, flagged out of their landmark's VRF: landmark-wise
    # matching sees the pruned VRF (the paper), the refinement projects every co-visible point. The
    # dropped points are redundant for matching but not for the final pose: 7Scenes recall at (5 cm,
    # 5 deg) 0.62 -> 0.78-0.84 on the shared queries and 0.72 -> 0.80-0.84 on held-out frames (same
    # recognizer); with PQ descriptors the map is 2.6 % of HM, below the pruned int8 map's 3.0 %
    # (docs/benchmarks.md, 2026-12-18). False: the dropped points are deleted (the paper's map).
    keep_pruned_for_refinement: bool = True
    descriptor_dim: int | None = None  # None: full dimension; fewer: truncated (ablation); 0: none
    # How map.h5 stores the point descriptors (pram.quantization): float16 | int8 (per-dimension scale) |
    # pq (product quantization trained on the map's descriptors, descriptor_pq_subvectors bytes a point).
    # With the pruned points kept for the refinement (above), 7Scenes recall at (5 cm, 5 deg) shared /
    # held-out: float16 0.84 / 0.86, int8 0.78 / 0.80, pq 0.82 / 0.82, (25 cm, 2 deg) 0.90-0.92 for all;
    # temple 1.00 / 1.00 for all three. Map / HM: 14.5, 8.0 and 3.2 % on 7Scenes (docs/benchmarks.md,
    # 2026-12-18): pq is the only one under the 5 % target; float16 is the exact fallback.
    descriptor_encoding: str = "pq"
    # Bytes per point with pq; the largest divisor of the descriptor dimension up to this is used.
    descriptor_pq_subvectors: int = 16
    # "auto" (docs/landmarks.md): the finest landmark count for which nearly every reference image
    # still sees >= auto_min_support points of a single landmark (enough for lambda_i PnP inliers).
    auto_min_support: int = 256
    auto_support_share: float = 0.9  # of the images that reach the support with one landmark per scene
    auto_min_landmarks: int = 4
    auto_max_landmarks: int = 512
    covisibility_min_points: int = 5  # an image "sees" a landmark with at least this many of its points
    seed: int = 0  # k-means++ initialisation
    # `pram update --add` (docs/architecture.md, "Updating a map"): a new 3D point within this many times
    # the scene's BIRCH subcluster radius (birch_threshold_for its labelled points and landmarks) of a
    # labelled point on the ground plane joins that point's landmark; farther points are new ground,
    # clustered into new landmarks at the scene's landmark density (points per landmark).
    update_new_ground_factor: float = 3.0
    # fewer new-ground points than this form no landmark of their own: they join their nearest landmark
    update_min_new_ground_points: int = 64


@dataclass
class RecognizerConfig:
    preset: str = "paper"
    num_blocks: int = 15
    num_heads: int = 4
    width: int = 256
    pos_hidden: tuple[int, ...] = (32, 64, 128, 256)
    mlp_ratio: float = 2.0  # hidden size of the feed-forward part, times width
    dropout: float = 0.0
    descriptor_dim: int = 0  # filled from the features at training time
    num_classes: int = 0  # lambda_l + 1, filled from the map at training time
    # Share of label-0 keypoints in the training data (filled at training time; 0: unknown). The
    # weighted loss trains P(0) up by (1 - r) / r against the true frequencies; the predicted label
    # divides that back out (see recognition.model.predicted_labels).
    train_label0_share: float = 0.0


# A "cpu" model sees far fewer steps than a GPU one, so it is narrow and shallow: the position MLP
# stays the paper's, the transformer is what shrinks.
RECOGNIZER_PRESETS: dict[str, dict[str, Any]] = {
    "paper": dict(num_blocks=15, num_heads=4, width=256),
    "cpu": dict(num_blocks=3, num_heads=4, width=96),
}


@dataclass
class TrainConfig:
    # Paper: Adam, batch 32 on GPU. Everything that shapes the weights counts steps, not seconds, so the
    # same WORK and seed give the same recognizer on an idle or a busy machine (pram.recognition.train):
    # a warmup + cosine over max_steps, or without it over horizon_steps, which a validation plateau
    # ends earlier. max_minutes is only a cap.
    lr: float = 3e-3
    weight_decay: float = 0.01  # AdamW; 0 gives the paper's plain Adam
    warmup_fraction: float = 0.05  # of the step budget
    final_lr_fraction: float = 0.02
    grad_clip: float = 1.0
    label_smoothing: float = 0.0
    batch_size: int = 6  # paper: 32 on GPU
    # Keypoints per sample drawn in [min, max] each step: attention cost grows with the square, and on
    # CPU more, cheaper steps converge faster than fewer, larger ones.
    min_keypoints: int = 128
    max_keypoints: int = 512
    jitter_px: float = 1.0  # std of the keypoint jitter
    scale_range: float = 0.15  # keypoint coordinates scaled by 1 +- this around a random centre
    # all keypoints of a sample shifted by up to this share of the image size and rotated by up to
    # this about the image centre (7Scenes, 0.1 and 10 deg: no gain within the run-to-run spread)
    shift_range: float = 0.0
    rotation_deg: float = 0.0
    # share of the keypoints with a 3D point whose descriptor is swapped, each step, for that of the
    # same point in another reference image (or augmented view) that observes it: the descriptor
    # changes a new viewpoint brings, which warped copies of one image do not show (7Scenes, 0.5, 4,000
    # steps: query precision@1 0.607 -> 0.610, within the run-to-run spread; docs/benchmarks.md)
    track_swap: float = 0.0
    # A reference keypoint without a 3D point takes the landmark of a map point (of the 10 reference
    # views nearest to its image) projecting within this many pixels under the image's pose, as the
    # evaluation labels query keypoints (EvalConfig.recognition_radius_px); 0: such keypoints are label 0.
    # 4,000 / 3,500 steps: query precision@1 7Scenes 0.607 -> 0.621 (held-out 0.603 -> 0.621), temple
    # 0.812 -> 0.862, recall the same over 3 RANSAC seeds (docs/benchmarks.md, 2026-12-19)
    densify_labels_px: float = 5.0
    # photometric + homography copies per reference image, extracted once (7Scenes, 15 min: 2 copies
    # precision@1 0.548, recall 0.70; 4 copies 0.566-0.569, 0.72 in two runs; 17 s more extraction)
    num_augmented: int = 4
    num_validation_views: int = 40  # held-out augmented views (never trained on) for model selection
    # A cap: a run it stops is not reproducible. None: cap_minutes_per_1000_steps per 1,000 steps of the
    # run's budget, at least 30 minutes: twice a step budget's time on 2 free cores (1.7-2.1 min per
    # 1,000 steps at 100-2,000 images), so that a machine busy enough to halve the step rate still
    # gives the same recognizer.
    max_minutes: float | None = None
    cap_minutes_per_1000_steps: float = 3.0
    max_steps: int | None = None  # exactly this many steps; None: the horizon or a plateau
    # The step budget of a default run: horizon_steps, or horizon_epochs passes over the training
    # samples (batch_size a step) where that is more. 7Scenes ran 9,861-10,354 steps in the 15 CPU
    # minutes an earlier time-boxed schedule gave it (docs/benchmarks.md); 10,000 steps are 30 passes
    # over the 2,000 samples of the 400-image building (recall 0.90), 6 over the 10,000 of the
    # 2,000-image one (0.62), so a larger place gets more steps, a small one the same 10,000.
    horizon_steps: int = 10_000
    horizon_epochs: float = 25.0
    # validation on the held-out views (model selection, plateau) every eval_every_steps, or at most
    # max_validations times in a run where that is less often: the plateau rule's patience is then the
    # same share of a long run as of a 10,000-step one
    eval_every_steps: int = 500
    max_validations: int = 20
    # default run: this many validations in a row without a gain of plateau_min_delta in precision cut
    # the learning rate by plateau_lr_factor; the plateau after plateau_max_cuts cuts ends the run.
    # Validations during the warmup do not count: a model still at its priors is not at a plateau.
    plateau_patience: int = 3
    plateau_min_delta: float = 0.002
    plateau_lr_factor: float = 0.3
    plateau_max_cuts: int = 2
    checkpoint_every_s: float = 60.0  # recognizer_last.pt for resuming (does not change the weights)
    seed: int = 0
    # `pram train` after `pram update` fine-tunes the recognizer it kept (docs/architecture.md, "Updating
    # a map"): a cosine over finetune_steps (max_steps, when given, instead; a plateau may end it
    # earlier) at finetune_lr_factor x lr; finetune_new_share of the batches' images are the images the
    # updates added (their augmented views too), the rest the old ones, so that old places stay known.
    finetune_steps: int = 2_000
    finetune_lr_factor: float = 0.5
    finetune_new_share: float = 0.5


@dataclass
class LocalizerConfig:
    outlier_threshold: float = 0.9  # lambda_s: drop keypoints with label-0 confidence above it
    num_candidates: int = 20  # lambda_c
    # The recognizer sees the query's keypoints in interleaved sets of at most this many, one batch
    # (it is trained on sets of 128-512, TrainConfig.max_keypoints). Attention costs the square of the
    # set size: 7Scenes (2048 keypoints) recognition 337 -> 125 ms, precision@1 0.611 -> 0.609, recall
    # the same within the RANSAC-seed spread (docs/benchmarks.md, "Hot path"). None: all at once.
    recognition_max_keypoints: int | None = 512
    # The recognizer's linear layers run in int8 (torch dynamic quantization, CPU only): less time in the
    # matrix products, slightly other probabilities. Off: with the other speed defaults 7Scenes recall at
    # (2 cm, 2 deg) -0.020 (docs/benchmarks.md, "Speed", 2026-12-22).
    recognition_int8: bool = False
    min_inliers: int = 64  # lambda_i
    # When no candidate reaches lambda_i inliers, the best one with at least this share of lambda_i is
    # refined with its co-visible landmarks and accepted if the refined pose has lambda_i inliers
    # (Localizer.second_chance; docs/benchmarks.md). 0: the paper's rule only.
    covisible_verification_ratio: float = 0.5
    # A landmark predicted for fewer query keypoints can never give min_inliers inliers, so it does
    # not take one of the num_candidates slots. None: min_inliers.
    min_candidate_keypoints: int | None = None
    # Also match the keypoints predicted as landmarks co-visible with the candidate (helps a weak
    # recognizer; the paper matches only the candidate's own keypoints).
    match_covisible_keypoints: bool = False
    # Match confidence the learned matcher needs in landmark-wise matching (MatcherConfig.min_score,
    # 0.1, is for mapping). Query-to-VRF matching sees far larger viewpoint changes than neighbouring
    # reference images, and its low-confidence matches are what lets a compact landmark give a wrong
    # pose with many inliers: 7Scenes recall at (5 cm, 5 deg) 0.66 -> 0.72 (docs/benchmarks.md).
    # None: the matcher's own setting.
    match_min_score: float | None = 0.3
    ransac: RansacConfig = field(default_factory=RansacConfig)
    # pycolmap | pycolmap-lm | poselib (localization.pose). pycolmap-lm: pycolmap's LO-RANSAC, then
    # pram's Levenberg-Marquardt on the objective of pycolmap's Ceres refinement, in a fraction of its
    # time: 7Scenes (250 frames) refinement 251 -> 138 ms, recall the same within 0.004, temple and
    # Strecha the same (docs/benchmarks.md, "Speed", 2026-12-22). A WORK built before keeps the
    # backend its datasets.json names.
    pose_backend: str = "pycolmap-lm"
    min_matches: int = 8
    # Nearest-neighbour fallback when the map's descriptors are truncated (ablation), on the kept dims;
    # also the ratio test of match_nn_first
    nn_ratio_test: float = 0.9
    # Each candidate is matched first by mutual nearest neighbours (a fraction of the learned matcher's
    # time); only when these matches do not give lambda_i inliers does the learned matcher run.
    # 7Scenes: 70 % of the queries verified so, matching 89 -> 4 ms (median), recall within 0.008;
    # temple 26 %, Strecha 50-86 %, recall the same (docs/benchmarks.md, "Speed", 2026-12-22).
    match_nn_first: bool = True
    # Not in the paper: after a candidate verifies, the later candidates not co-visible with it are
    # verified and refined too, and the pose with more inliers after the refinement is kept
    # (Localizer.check_alternative). Identical rooms verify either way; the points around the right
    # one confirm it: the 400-image building (seed 1), one query 4.08 m off with 494 inliers, right
    # with 1,007 (docs/benchmarks.md). Off: the first verified candidate is the answer (the paper).
    check_alternative: bool = False
    refine: bool = True
    # Before the match-by-projection rounds, the query keypoints predicted as this many more co-visible
    # landmarks (those with the most keypoints) are matched with their VRFs too, and the pose from all
    # landmark-wise matches pooled is the refinement's start when it has more inliers: a pose from one
    # compact landmark is poorly conditioned away from it. 0: start from the verified pose (the paper).
    # Measured on 7Scenes with 2 and 4 landmarks: no gain that holds on held-out frames, 1.5x the time
    # (docs/benchmarks.md, 2026-12-18); an option for that comparison.
    refine_pooled_landmarks: int = 0
    # Match-by-projection rounds, each with the pose of the last: co-visible points are matched to
    # keypoints within this many pixels. Wide first: a pose from one compact landmark can be off by
    # tens of pixels elsewhere in the image. 7Scenes (100 frames) recall at (25 cm, 2 deg) 0.81 with
    # (25, 25), 0.87 with (60, 30, 15) (docs/benchmarks.md).
    refine_radius_px: tuple[float, ...] = (60.0, 30.0, 15.0)
    # The rounds are run again from the refined pose while each pass ends with more inliers, up to
    # this many passes: from a verified pose tens of cm off, one pass often stops in a pose ~30 cm /
    # 6 deg off that explains the far points only. 7Scenes recall at (5 cm, 5 deg) / (25 cm, 2 deg),
    # shared / held-out queries: 1 pass 0.80 / 0.90, 0.82 / 0.88; 4 passes 0.90 / 0.96, 0.88 / 0.96,
    # ~300 ms more per query (docs/benchmarks.md, "Refinement passes").
    refine_passes: int = 4
    # ... but only when the first pass moved the inliers' projections by more than this many pixels
    # (median) from the verified pose: a start that was close already gains nothing from more passes.
    # 7Scenes (250 frames): 58 % of the queries stop after one pass, recall unchanged; temple 98 %
    # (docs/benchmarks.md, "Speed", 2026-12-22). 0: the passes run whatever the first one did.
    refine_again_shift_px: float = 5.0
    # A pass after the first ends at its widest round when that round's pose projects the inliers
    # within this many pixels (median) of where the last pass's pose did: the narrower rounds would
    # only return to the same pose. 7Scenes over 3 RANSAC seeds x 2 query sets: the same recall with
    # 0.5 px (0.897 / 0.977), 13 % less time per query; 1 px 18 % and one localization fewer
    # (docs/benchmarks.md, 2026-12-18 evening). 0: every pass runs all its rounds.
    refine_still_px: float = 0.5
    # The widest round of a pass matches at most this many of the points (evenly spread over them):
    # its pose is only the start of the narrower rounds, which use every point. 7Scenes (17k points
    # co-visible): with the other speed defaults 3.64x -> 3.49x the extraction time, recall within
    # 0.008 (alone, with every pass running, -0.016 at (2 cm, 2 deg): docs/benchmarks.md, "Speed",
    # 2026-12-22). 0: every point.
    refine_wide_round_max_points: int = 4000
    refine_descriptor_min_sim: float = 0.5
    # All query keypoints take part in the refinement, not only those kept by the outlier removal: a
    # keypoint the recognizer missed can still match a co-visible point (7Scenes: recall 0.46 -> 0.52).
    refine_all_keypoints: bool = True
    # True: the co-visible points projected with the initial pose are matched by the learned matcher
    # (positions + descriptors); False: mutual best descriptor inside refine_radius_px.
    refine_with_matcher: bool = False


@dataclass
class TrackerConfig:
    """Frame-to-frame tracking (pram.localization.tracker): the map points of the landmarks seen in the
    last frame are projected with a constant-velocity prediction and matched by projection; a frame
    whose tracked pose fails verification is relocalized with the full Algorithm 1 (LocalizerConfig)."""
    # Match-by-projection rounds, as refine_radius_px: the first absorbs the prediction's error
    # (constant velocity misses by a few to tens of pixels on hand-held video), the second tightens.
    radius_px: tuple[float, ...] = (40.0, 15.0)
    # The first round projects only (at most this many of) the previous frame's inlier points, when it
    # was tracked: an intermediate pose needs no more, and the wide radius is the costly one.
    max_seed_points: int = 300
    # Cosine similarity a keypoint needs to its projected point's descriptor. Stricter than the
    # refinement's 0.5: there the pose is already verified, here the matches are the verification, and
    # a pose near the prediction collects matches within the radius by construction. Demo room, the
    # first frame after a cut predicted from the frames before: matches by projection have median
    # similarity 0.6-0.7 (0.93 at the true pose), and with 0.5 the tracker accepted a pose 170 deg off.
    descriptor_min_sim: float | None = 0.8  # None: LocalizerConfig.refine_descriptor_min_sim
    # After verification, one more round at this radius with LocalizerConfig.refine_descriptor_min_sim
    # (kept when it has at least as many inliers). 0: none. 7Scenes recall at (5 cm, 5 deg) with 15 px:
    # queries in order 0.68 -> 0.64, dense run 1.00 -> 0.88, cut run 0.76 -> 0.82, at twice the time.
    polish_radius_px: float = 0.0
    # As LocalizerConfig.refine_passes: the rounds again from the tracked pose while the inliers grow.
    # 7Scenes with 3: recall at (5 cm, 5 deg) queries in order 0.88 -> 0.86, cut run 0.90 -> 0.92, at
    # 0.35-0.37x single-image time instead of 0.25-0.27x (docs/benchmarks.md, tracking, 2026-12-18).
    passes: int = 1
    min_inliers: int | None = None  # None: LocalizerConfig.min_inliers (lambda_i)
    # A tracked pose with fewer inliers than this share of the last frame's is checked by relocalizing
    # (Algorithm 1 on the same features; the tracked pose is kept if that fails or finds fewer
    # inliers). 7Scenes, the frame after a 55-frame gap: tracked 27 cm / 5.5 deg off with 485 inliers
    # after 896; Algorithm 1: 964.
    min_inlier_ratio: float = 0.6
    # A tracked pose with fewer inliers than this share of those of the last frame Algorithm 1 ran on
    # is checked the same way. Drift into a wrong pose loses inliers slowly, frame by frame, so the
    # last frame's count does not show it: 7Scenes frames 452-497 (queries in order, 5 frames
    # apart), tracked 727 -> 598 -> 677 inliers at 9-12 cm while Algorithm 1 found 804-874 at 3-6 cm.
    # A checked frame keeps whichever pose has more inliers. 0: no such check.
    check_inlier_ratio: float = 0.8
    # A tracked pose farther from the prediction than this, and than 3x the camera's median motion per
    # frame over the last 5 frames, is checked the same way. 7Scenes queries in order (5 frames apart):
    # the prediction missed by at most 6.6 cm / 3.3 deg, while the one step into a wrong pose (frame
    # 467, seed 2) moved 41 cm / 6.3 deg from it, with 656 inliers where Algorithm 1 found 872.
    check_translation_m: float = 0.15
    check_rotation_deg: float = 5.0
    # A tracked pose farther than this from the prediction is a tracking failure, not motion; a
    # relocalized frame farther than this from the relocalized frame before it followed a cut.
    max_translation_m: float = 0.5
    max_rotation_deg: float = 20.0
    # Predict with the motion between the two previous frames when the last was tracked from the one
    # before, or when both were relocalized and are not a cut apart (max_translation_m); otherwise,
    # and with False, the last pose itself. A camera too fast for radius_px from the last pose (the
    # demo room at 9 cm and 7 deg per frame) was relocalized on every frame without the second case.
    constant_velocity: bool = True


@dataclass
class BaselineConfig:
    """Hierarchical method (hloc-like): VLAD retrieval + 2D-2D matching + PnP (pram.baseline)."""
    num_retrieved: int = 20  # k, as in the paper
    # VLAD over the map's own local descriptors (no download): a k-means vocabulary of this many words
    vocabulary_size: int = 64
    vocabulary_samples: int = 100_000  # reference descriptors the k-means is fitted on (sampled)
    power_norm: float = 0.5  # signed power normalisation of the VLAD vector (0.5: signed square root)
    seed: int = 0
    ransac: RansacConfig = field(default_factory=RansacConfig)
    min_matches: int = 8  # 2D-3D matches needed to try a pose
    min_inliers: int = 0  # hloc accepts any pose RANSAC returns; > 0 turns low-inlier poses into failures
    refine: bool = True  # non-linear refinement on the RANSAC inliers


@dataclass
class EvalConfig:
    # recall thresholds (metres, degrees), reported as METRICS.json's recall keys. (2 cm, 2 deg) and
    # (1 cm, 1 deg) tell methods apart on 7-Scenes' SfM pseudo GT, where (5 cm, 5 deg) is near 1.0 for all.
    thresholds: tuple[tuple[float, float], ...] = ((0.01, 1.0), (0.02, 2.0), (0.05, 5.0), (0.25, 2.0),
                                                   (0.5, 5.0), (5.0, 10.0))
    # A query keypoint takes the label of a map point projecting this close. Not the keypoint noise
    # alone: the query's GT pose and the map disagree a little too (7Scenes, SfM pseudo GT: matched
    # keypoints lie a median 2.3 px from their points' projections, against 1.5 px in the reference
    # images). Against labels made as the training labels are (the query matched to its 10 nearest
    # reference images), the rule agrees on 72 % of keypoints at 3 px, 82 % at 4 px, 85.0 % at 5 px,
    # 85.8 % at 6 px (benchmarks/labelling.py --match-truth, docs/benchmarks.md, 2026-12-21).
    recognition_radius_px: float = 5.0
    # ... among the points seen by this many reference images nearest to the query (0: all points)
    recognition_visibility_neighbors: int = 10
    # `evaluate --align`: past this median orientation error of the aligned mapping cameras, the map and
    # the GT disagree on more than the frame (7Scenes' KinectFusion poses vs an SfM map: 8.6 deg, the
    # images turn by 0.82x the GT's angles; benchmarks/gt_consistency.py), and it is said so.
    align_rotation_warn_deg: float = 2.0


@dataclass
class PramConfig:
    features: FeatureConfig = field(default_factory=FeatureConfig)
    matcher: MatcherConfig = field(default_factory=MatcherConfig)
    pairs: PairsConfig = field(default_factory=PairsConfig)
    reconstruction: ReconstructionConfig = field(default_factory=ReconstructionConfig)
    sfm: SfmConfig = field(default_factory=SfmConfig)
    landmarks: LandmarkConfig = field(default_factory=LandmarkConfig)
    recognizer: RecognizerConfig = field(default_factory=RecognizerConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    localizer: LocalizerConfig = field(default_factory=LocalizerConfig)
    baseline: BaselineConfig = field(default_factory=BaselineConfig)
    evaluation: EvalConfig = field(default_factory=EvalConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "PramConfig":
        """The inverse of to_dict. An unknown stage or key is a PramError naming it (a typo in a preset
        is never ignored); keys that earlier versions wrote into WORK/datasets.json are read as before."""
        return _dataclass_from_dict(cls, _migrated(d), "")

    def updated(self, overrides: dict[str, dict[str, Any]]) -> "PramConfig":
        """A copy with `overrides` ({section: {key: value}}, as parse_overrides gives) applied; a nested
        section (localizer.ransac) is merged key by key."""
        d = self.to_dict()
        for stage, values in overrides.items():
            if stage not in d:
                raise PramError(f"unknown configuration section {stage!r} (known: {', '.join(d)})")
            _merge(d[stage], values)
        return PramConfig.from_dict(d)


def _merge(d: dict[str, Any], values: dict[str, Any]) -> dict[str, Any]:
    for k, v in values.items():
        if isinstance(v, dict) and isinstance(d.get(k), dict):
            _merge(d[k], v)
        else:
            d[k] = v
    return d


def updated_section(obj: Any, values: dict[str, Any], section: str = "") -> Any:
    """A copy of a configuration dataclass (TrackerConfig, ServeConfig, ...) with `values` applied as
    PramConfig.updated applies one section: an unknown key is a PramError naming it."""
    return _dataclass_from_dict(type(obj), _merge(dataclasses.asdict(obj), values),
                                f"{section}." if section else "")


def _dataclass_from_dict(cls: type, d: Any, where: str) -> Any:
    if not isinstance(d, dict):
        raise PramError(f"configuration {where or 'root'}: expected a mapping, got {type(d).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise PramError(f"unknown configuration key {where + unknown[0]!r} (known in "
                        f"{where.rstrip('.') or 'the configuration'}: {', '.join(fields)})")
    kwargs = {}
    for k, v in d.items():
        f = fields[k]
        nested = f.default_factory if f.default_factory is not dataclasses.MISSING else None  # type: ignore[misc]
        if dataclasses.is_dataclass(nested):
            kwargs[k] = _dataclass_from_dict(nested, v, f"{where}{k}.")
        else:
            kwargs[k] = _untuple(v)
    return cls(**kwargs)


# Keys earlier versions saved in WORK/datasets.json: (section, key) -> None (retired) or a new path
_LEGACY_KEYS: dict[tuple[str, str], tuple[str, ...] | None] = {
    ("reconstruction", "min_track_length"): None,
    ("train", "eval_every_s"): None,  # validation is scheduled by steps (eval_every_steps)
    ("pairs", "exhaustive_max_images"): None,  # now SfmConfig.exhaustive_max_images
    **{(s, f"ransac_{k}"): ("ransac", k) for s in ("localizer", "baseline")
       for k in ("threshold_px", "max_iterations", "seed")},
}


def _migrated(d: dict[str, Any]) -> dict[str, Any]:
    if not isinstance(d, dict):
        return d
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in d.items()}
    for (section, key), new in _LEGACY_KEYS.items():
        sub = out.get(section)
        if isinstance(sub, dict) and key in sub:
            value = sub.pop(key)
            if new is not None:
                sub.setdefault(new[0], {})[new[1]] = value
    train = out.get("train")
    if isinstance(train, dict) and train.get("max_steps") == 200_000:  # the old "no step limit"
        train["max_steps"] = None
    if isinstance(train, dict) and train.get("max_minutes") == 30.0 and "cap_minutes_per_1000_steps" not in train:
        train["max_minutes"] = None  # the old fixed default cap: now one that grows with the step budget
    return out


@dataclass
class ServeConfig:
    """`pram serve` (not in the paper: sized for a small CPU machine)."""
    host: str = "127.0.0.1"  # loopback unless asked: the service has no auth without a token file
    port: int = 8000
    workers: int = 0  # localization threads; 0: one per core, at most 2 (a localize already uses 2 cores)
    # torch's intra-op threads (process-wide, set at start): 0: max(1, cores // workers), so two workers
    # on two cores run one thread each instead of four threads fighting over two cores
    torch_threads: int = 0
    queue_size: int = 8  # requests waiting for a worker; past it: 503 with Retry-After
    max_upload_mb: float = 20.0
    max_pixels: int = 40_000_000  # decoded image area (an 8K photo is 33 MP)
    graceful_timeout_s: float = 30.0  # SIGTERM: in-flight requests get this long to finish
    # POST /v1/track: streaming tracks kept at once (least recently used first out), and how long an
    # idle one is kept. A Tracker holds a few poses and point ids: tracks cost little memory.
    max_tracks: int = 64
    track_idle_timeout_s: float = 300.0


def _untuple(v: Any) -> Any:
    if isinstance(v, list):
        return tuple(_untuple(x) for x in v)
    return v


# Per-dataset presets (paper Sec. 4): landmarks per scene, candidates, inliers.
DATASET_PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "indoor": {"landmarks": {"num_landmarks": 16}, "localizer": {"num_candidates": 20, "min_inliers": 64}},
    "7scenes": {"landmarks": {"num_landmarks": 16}, "localizer": {"num_candidates": 20, "min_inliers": 64}},
    "12scenes": {"landmarks": {"num_landmarks": 16}, "localizer": {"num_candidates": 20, "min_inliers": 64}},
    "cambridge": {"landmarks": {"num_landmarks": 32}, "localizer": {"num_candidates": 20, "min_inliers": 128}},
    "aachen": {"landmarks": {"num_landmarks": 512}, "localizer": {"num_candidates": 50, "min_inliers": 128}},
    # a large posed indoor place (the scale benchmark's synthetic buildings): landmarks grow with the
    # place, and pairs are matched under the known poses, whose cost per image stays flat with its size
    # (docs/benchmarks.md, "Scale benchmark"); the indoor localizer values
    "building": {"landmarks": {"num_landmarks": "auto", "direction_weight": 2.0}, "matcher": {"mapping": "guided"},
                 "localizer": {"num_candidates": 20, "min_inliers": 64, "check_alternative": True}},
}


def preset_config(name: str | None = None) -> PramConfig:
    cfg = PramConfig()
    if name:
        if name not in DATASET_PRESETS:
            raise PramError(f"unknown dataset preset {name!r}; choose from {', '.join(sorted(DATASET_PRESETS))}")
        cfg = cfg.updated(DATASET_PRESETS[name])
    return cfg


# ---------------------------------------------------------------------------------------------
# Command-line overrides: `--set SECTION.KEY=VALUE` (pram.cli, and the benchmarks)

OVERRIDE_SYNTAX = ("SECTION.KEY=VALUE; VALUE as the key's type: 16, 0.5, true/false, none, text; "
                   "a tuple 60,30,15; pairs 0.05,5;0.25,2; or JSON")


def config_sections() -> dict[str, type]:
    """PramConfig's sections: name -> dataclass."""
    hints = typing.get_type_hints(PramConfig)
    return {f.name: hints[f.name] for f in dataclasses.fields(PramConfig)}


def override_keys(sections: dict[str, type] | None = None) -> dict[str, Any]:
    """Every settable key as 'section.key' (nested: 'localizer.ransac.seed') -> its type."""
    out: dict[str, Any] = {}

    def walk(prefix: str, cls: type) -> None:
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            tp = hints[f.name]
            if dataclasses.is_dataclass(tp):
                walk(f"{prefix}{f.name}.", tp)
            else:
                out[prefix + f.name] = tp
    for name, cls in (sections or config_sections()).items():
        walk(f"{name}.", cls)
    return out


def parse_overrides(items: Sequence[str], sections: dict[str, type] | None = None,
                    option: str = "--set") -> dict[str, dict[str, Any]]:
    """["localizer.num_candidates=5", "evaluation.thresholds=0.05,5;0.25,2"] -> {"localizer":
    {"num_candidates": 5}, "evaluation": {"thresholds": ((0.05, 5.0), (0.25, 2.0))}}, every value parsed
    to its field's type (parse_value). `sections` (name -> dataclass; default PramConfig's) are the
    settable ones. An item that is not SECTION.KEY=VALUE, an unknown section or key (the message names
    the closest keys) or a value of the wrong type is a one-line PramError. A key given twice: the last
    wins. Nested keys (localizer.ransac.seed=1) give nested dicts, which PramConfig.updated merges."""
    sections = sections or config_sections()
    keys = override_keys(sections)
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        key, eq, text = item.partition("=")
        key = key.strip()
        if not eq or "." not in key or not key.split(".")[0] or not key.split(".")[-1]:
            hint = _closest(key, keys)
            raise PramError(f"{option} {item or repr(item)}: expected {OVERRIDE_SYNTAX.split(';')[0]}"
                            + (f" (closest keys: {', '.join(hint)})" if hint else ""))
        section, *path = key.split(".")
        if section not in sections:
            hint = _closest(key, keys)
            raise PramError(f"{option} {item}: unknown configuration section {section!r} ("
                            + (f"closest keys: {', '.join(hint)}" if hint else f"sections: {', '.join(sections)}")
                            + ")")
        if key not in keys:
            cls = _nested_class(sections[section], path)
            if cls is not None:  # a nested section itself: a JSON object of its keys
                tp: Any = cls
            else:
                hint = _closest(key, keys)
                known = [k for k in keys if k.startswith(section + ".")]
                raise PramError(f"{option} {item}: unknown configuration key {key!r} ("
                                + (f"closest: {', '.join(hint)}" if hint else
                                   f"keys of {section}: {', '.join(k[len(section) + 1:] for k in known)}") + ")")
        else:
            tp = keys[key]
        try:
            value = parse_value(text, tp)
        except ValueError as e:
            detail = f" ({e})" if str(e) else ""
            raise PramError(f"{option} {item}: {key} takes {type_description(tp)}, not {text!r}{detail}") from None
        d = out.setdefault(section, {})
        for p in path[:-1]:
            d = d.setdefault(p, {})
        d[path[-1]] = value
    return out


def _nested_class(cls: type, path: list[str]) -> type | None:
    for p in path:
        fields = {f.name for f in dataclasses.fields(cls)}
        if p not in fields:
            return None
        cls = typing.get_type_hints(cls)[p]
        if not dataclasses.is_dataclass(cls):
            return None
    return cls


def _closest(key: str, keys: dict[str, Any]) -> list[str]:
    """The known keys nearest to `key`: by the whole name, else by its last part ('num_candidate' ->
    localizer.num_candidates)."""
    hit = difflib.get_close_matches(key, list(keys), n=3, cutoff=0.6)
    if not hit:
        last = key.rsplit(".", 1)[-1]
        by_last: dict[str, list[str]] = {}
        for k in keys:
            by_last.setdefault(k.rsplit(".", 1)[-1], []).append(k)
        for name in difflib.get_close_matches(last, list(by_last), n=3, cutoff=0.7):
            hit += by_last[name]
    return hit[:3]


_TRUE, _FALSE = {"true", "yes", "on", "1"}, {"false", "no", "off", "0"}


def parse_value(text: str, tp: Any) -> Any:
    """The command line's text of a value -> a value of type `tp` (a dataclass field's type). Text that
    starts with [ { or " is read as JSON; otherwise: int / float as Python reads them, bool true/false
    (yes/no, on/off, 1/0), None as none or null (only where the type allows None), str as given, a
    tuple comma-separated (60,30,15) and a tuple of tuples ';'-separated (0.05,5;0.25,2). ValueError
    when the value does not fit."""
    s = text.strip()
    if s[:1] in ("[", "{", '"'):
        try:
            decoded = json.loads(s)
        except ValueError:
            if not (tp is str or str in typing.get_args(tp)):
                raise ValueError("not valid JSON") from None
        else:
            return _coerce(decoded, tp, from_text=False)
    return _coerce(s, tp, from_text=True)


def _number(kind: type, text: str) -> Any:
    try:
        return kind(text)
    except ValueError:
        raise ValueError("") from None


def _coerce(v: Any, tp: Any, from_text: bool) -> Any:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is Union or origin is types.UnionType:
        if type(None) in args and (v is None or (from_text and isinstance(v, str) and v.lower() in ("none", "null"))):
            return None
        for a in sorted((a for a in args if a is not type(None)), key=lambda a: a is str):  # str last
            try:
                return _coerce(v, a, from_text)
            except ValueError:
                pass
        raise ValueError("")
    if v is None:
        raise ValueError("")
    if tp is bool:
        if isinstance(v, bool):
            return v
        if from_text and isinstance(v, str) and v.lower() in _TRUE | _FALSE:
            return v.lower() in _TRUE
        raise ValueError("")
    if tp is int:
        if isinstance(v, int) and not isinstance(v, bool):
            return v
        if from_text and isinstance(v, str):
            return _number(int, v)
        raise ValueError("")
    if tp is float:
        if isinstance(v, bool):
            raise ValueError("")
        if isinstance(v, (int, float)):
            f = float(v)
        elif from_text and isinstance(v, str):
            f = _number(float, v)
        else:
            raise ValueError("")
        if not math.isfinite(f):
            raise ValueError("not finite")
        return f
    if tp is str:
        if isinstance(v, str):
            return v
        raise ValueError("")
    if origin is tuple:
        if from_text and isinstance(v, str):
            inner = args[0] if args else str
            sep = ";" if typing.get_origin(inner) is tuple else ","
            parts = [p.strip() for p in v.split(sep)] if v.strip() else []
        elif isinstance(v, (list, tuple)):
            parts = list(v)
        else:
            raise ValueError("")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(p, args[0], from_text) for p in parts)
        if len(parts) != len(args):
            raise ValueError(f"{len(args)} values, got {len(parts)}")
        return tuple(_coerce(p, a, from_text) for p, a in zip(parts, args))
    if dataclasses.is_dataclass(tp):
        if not isinstance(v, dict):
            raise ValueError("")
        hints = typing.get_type_hints(tp)
        names = [f.name for f in dataclasses.fields(tp)]
        unknown = sorted(set(v) - set(names))
        if unknown:
            raise ValueError(f"no key {unknown[0]!r}; keys: {', '.join(names)}")
        return {k: _coerce(x, hints[k], from_text) for k, x in v.items()}
    raise ValueError("")


def type_description(tp: Any) -> str:
    """What a value of type `tp` looks like on the command line, for error messages."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is Union or origin is types.UnionType:
        names = [type_description(a) for a in args if a is not type(None)]
        if type(None) in args:
            names.append("none")
        return " or ".join(names)
    if tp is bool:
        return "true or false"
    if tp is int:
        return "a whole number"
    if tp is float:
        return "a number"
    if tp is str:
        return "text"
    if origin is tuple:
        inner = args[0] if args else str
        if typing.get_origin(inner) is tuple:
            return (f"a tuple of {len(typing.get_args(inner))}-number tuples, ';' between them "
                    "(e.g. 0.05,5;0.25,2) or a JSON list of lists")
        if len(args) == 2 and args[1] is Ellipsis:
            what = {int: "whole numbers", float: "numbers", str: "texts"}.get(inner, type_description(inner))
            return f"{what} separated by commas (e.g. 60,30,15) or a JSON list"
        return f"{len(args)} values separated by commas or a JSON list"
    if dataclasses.is_dataclass(tp):
        return f"a JSON object of {tp.__name__} keys (or set one: SECTION.KEY.SUBKEY=VALUE)"
    return getattr(tp, "__name__", str(tp))
