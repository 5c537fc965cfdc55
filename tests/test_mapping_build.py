"""`pram map` with the posed-mapping options: guided matching, pairs by overlap, resuming, signatures."""
from __future__ import annotations

import h5py
import pytest

from pram import PramError
from pram.config import FeatureConfig, PramConfig


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from pram.demo.scene import generate_scene
    return generate_scene(tmp_path_factory.mktemp("mapping") / "scene", seed=3, num_mapping=16, num_queries=3,
                          width=320, height=240)


def test_guided_overlap_map_resumes_after_an_interrupted_matching(scene, tmp_path, monkeypatch):
    import pram.mapping.guided as guided
    from pram.datasets.layout import load_datasets
    from pram.mapping.build import build_reference_models
    from pram.work import WorkDir
    cfg = PramConfig().updated({"features": {"name": "sift"}, "matcher": {"mapping": "guided"},
                                "pairs": {"rule": "overlap", "max_pairs_per_image": 3}})
    datasets = load_datasets([scene])
    real, calls = guided.guided_match, {"n": 0, "die_at": 8}

    def counting(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == calls["die_at"]:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(guided, "guided_match", counting)
    work = tmp_path / "W"
    with pytest.raises(KeyboardInterrupt):
        build_reference_models(datasets, WorkDir(work), cfg)
    with h5py.File(work / "matches.partial.h5", "r") as f:
        assert len(f) == 7  # the pairs matched before the interruption are on disk
    calls.update(n=0, die_at=-1)
    s = build_reference_models(datasets, WorkDir(work), cfg)
    scene_summary = s["scenes"][datasets[0].name]
    assert calls["n"] == scene_summary["pairs"] - 7  # only the pairs not matched before
    assert scene_summary["matcher"] == "guided" and scene_summary["pair_rule"] == "overlap"
    assert scene_summary["points3d"] > 100 and scene_summary["images_registered"] == 16
    # guided matches lie within the epipolar band the verification applies: (almost) all pass it
    assert 0.99 * scene_summary["matches"] <= scene_summary["matches_verified"] <= scene_summary["matches"]
    assert scene_summary["pairs_verified"] <= scene_summary["pairs"]
    ov = scene_summary["overlap_pairs"]
    assert ov["images_with_seed_depths"] == 16 and ov["pairs"] == scene_summary["pairs"] <= 16 * (3 + 3)
    assert (work / "matches.h5").is_file() and not (work / "matches.partial.h5").exists()


def test_guided_matching_is_for_posed_scenes_only_and_options_are_checked(scene):
    from pram.datasets.layout import load_dataset
    from pram.features import get_matcher
    from pram.mapping.build import check_mapping_options, mapping_matcher
    from pram.mapping.guided import GuidedPairMatcher
    cfg = PramConfig().updated({"features": {"name": "sift"}, "matcher": {"mapping": "guided"}})
    learned = get_matcher("sift", cfg.matcher)
    ds = load_dataset(scene)
    assert isinstance(mapping_matcher(cfg, ds, learned), GuidedPairMatcher)
    ds.poses = {}  # the same images without poses: SfM, the learned matcher
    assert mapping_matcher(cfg, ds, learned) is learned
    with pytest.raises(PramError, match="matcher.mapping"):
        check_mapping_options(PramConfig().updated({"matcher": {"mapping": "glue"}}))
    with pytest.raises(PramError, match="pairs.rule"):
        check_mapping_options(PramConfig().updated({"pairs": {"rule": "all"}}))


@pytest.mark.parametrize("section, key, value", [
    ("matcher", "guided_epipolar_px", 0.0), ("matcher", "guided_ratio", 1.5), ("matcher", "guided_min_similarity", 2.0),
    ("pairs", "seed_neighbors", 0), ("pairs", "max_pairs_per_image", -1), ("pairs", "min_overlap", 1.2),
    ("pairs", "good_angle_deg", -3.0),
])
def test_impossible_mapping_values_are_one_line_errors_naming_the_key(section, key, value, tmp_path):
    from pram.mapping.build import build_reference_models, check_mapping_options
    from pram.work import WorkDir
    cfg = PramConfig().updated({section: {key: value}})
    with pytest.raises(PramError, match=rf"^{section}\.{key} must be .*, not {value}$"):
        check_mapping_options(cfg)
    with pytest.raises(PramError, match=rf"^{section}\.{key}"):  # before any work: nothing written
        build_reference_models([], WorkDir(tmp_path / "W"), cfg)
    assert not (tmp_path / "W").exists()


def test_the_signature_of_learned_mapping_is_what_earlier_works_were_built_with():
    from pram.mapping.build import feature_signature
    earlier = repr((sorted(FeatureConfig().__dict__.items()),
                    [("min_score", 0.1), ("mutual", True), ("name", None), ("ratio_test", 0.8)]))
    assert feature_signature(PramConfig()) == earlier  # their features.h5 / matches.h5 resume
    guided = PramConfig().updated({"matcher": {"mapping": "guided"}})
    other = PramConfig().updated({"matcher": {"mapping": "guided", "guided_ratio": 0.8}})
    assert len({feature_signature(c) for c in (PramConfig(), guided, other)}) == 3


def test_verified_pairs_reads_one_pair_at_a_time_and_counts_what_it_keeps(tmp_path):
    import numpy as np

    from pram.config import ReconstructionConfig
    from pram.features.base import Features
    from pram.geometry import Camera
    from pram.mapping.reconstruction import pair_key, verified_pairs
    from helpers import look_at
    cam = Camera("PINHOLE", 640, 480, np.array([500.0, 500.0, 320.0, 240.0]))
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(-2, 2, 60), np.full(60, 4.0), rng.uniform(-1.5, 1.5, 60)])
    poses = {"a": look_at([0, 0, 0], [0, 4, 0]), "b": look_at([0.5, 0, 0], [0.5, 4, 0]),
             "c": look_at([1.0, 0, 0], [1.0, 4, 0])}
    feats = {}
    for n, p in poses.items():
        x = (X @ p.R.T + p.t) @ cam.K.T
        kp = (x[:, :2] / x[:, 2:] - 0.5).astype(np.float32)
        feats[n] = Features(kp, np.ones(60, np.float32), np.zeros((60, 0), np.float32), (640, 480))
    right = np.stack([np.arange(60), np.arange(60)], 1)
    wrong = np.stack([np.arange(60), np.roll(np.arange(60), 7)], 1)
    import h5py
    path = tmp_path / "matches.h5"
    with h5py.File(path, "w") as f:
        for (a, b), m in ((("a", "b"), np.concatenate([right[:40], wrong[40:]])), (("a", "c"), wrong[:20])):
            f.create_group(pair_key(a, b)).create_dataset("matches", data=m.astype(np.int32))
    cams = {n: cam for n in poses}
    it = verified_pairs(feats, path, [("a", "b"), ("a", "c"), ("b", "c")], cams, poses, ReconstructionConfig())
    a, b, num, m = next(it)  # the first pair before the others are read (b, c is not even in the file)
    assert (a, b, num) == ("a", "b", 60) and np.array_equal(m, right[:40])
    assert next(it)[2:] == (20, None)  # nothing within 4 px: fewer than min_matches
    with pytest.raises(PramError, match=r"no matches of the pair b, c in .*matches.h5"):
        next(it)
