"""Quantized map descriptors: int8 / product quantization round trips, map files of each encoding,
the recognizer key across encodings, localization on an int8 map."""
from __future__ import annotations

import dataclasses

import h5py
import numpy as np
import pytest

from pram import PramError
from pram.config import LandmarkConfig
from pram.mapfile import compute_map_id, encode_map_descriptors, load_map, save_map
from pram.quantization import (DescriptorRows, decode_descriptors, decode_int8, decode_pq, encode_descriptors, encode_int8, stored_bytes_per_point,
                               encode_pq)
from test_localization import CAM, make_localizer, one_hot_probs, query_pose, synthetic_map, synthetic_query
from test_mapfile import assert_edit_and_removal_detected, make_map


def unit_rows(rng, n, d):
    x = rng.normal(size=(n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_int8_error_is_at_most_half_a_step_per_dimension():
    rng = np.random.default_rng(0)
    x = unit_rows(rng, 2000, 64)
    x[:, 5] *= 10  # dimensions of very different ranges each get their own scale
    x[:, 7] = 0  # a dimension that is zero everywhere
    codes, scale = encode_int8(x)
    assert codes.dtype == np.int8 and scale.shape == (64,) and np.all(scale > 0)
    assert np.abs(codes).max() == 127
    err = np.abs(decode_int8(codes, scale) - x)
    assert np.all(err <= scale[None, :] / 2 + 1e-7)
    assert np.all(decode_int8(codes, scale)[:, 7] == 0)
    assert scale[5] > 5 * np.median(scale)


def test_pq_is_exact_when_every_point_can_have_its_centroid_and_close_otherwise():
    rng = np.random.default_rng(1)
    few = unit_rows(rng, 200, 64)  # fewer points than 256 centroids: each sub-vector keeps its own
    codes, cb = encode_pq(few, 16)
    assert codes.shape == (200, 16) and codes.dtype == np.uint8 and cb.shape == (16, 200, 4)
    assert cb.dtype == np.float16
    np.testing.assert_allclose(decode_pq(codes, cb), few, atol=2e-3)  # float16 codebooks

    x = unit_rows(rng, 3000, 64)
    codes, cb = encode_pq(x, 16, seed=0)
    rec = decode_pq(codes, cb)
    # trained on the data: far better than a sub-vector's mean, and deterministic for a seed
    rel = np.linalg.norm(rec - x, axis=1).mean()
    assert rel < 0.6 * np.linalg.norm(x - x.mean(0), axis=1).mean()
    assert np.array_equal(encode_pq(x, 16, seed=0)[0], codes)
    with pytest.raises(PramError, match="divides"):
        encode_pq(x, 10)
    with pytest.raises(PramError, match="codebooks"):
        decode_pq(codes[:, :8], cb)


def test_pq_trains_on_a_bounded_sample_and_encodes_every_point():
    """Above max_train descriptors the codebooks come from a seeded sample (the training cost stops
    growing with the map), every point is still encoded against them, nearly as well as when training
    on all; at or below it, the sample is everything (the codes of small maps are as before)."""
    rng = np.random.default_rng(2)
    x = unit_rows(rng, 4000, 64)
    full_codes, full_cb = encode_pq(x, 16, seed=0, max_train=4000)
    assert np.array_equal(encode_pq(x, 16, seed=0)[0], full_codes)  # 4,000 <= the default bound
    codes, cb = encode_pq(x, 16, seed=0, max_train=1000)
    assert codes.shape == (4000, 16) and cb.shape == full_cb.shape
    assert not np.array_equal(cb, full_cb)  # trained on other points
    assert np.array_equal(encode_pq(x, 16, seed=0, max_train=1000)[0], codes)  # the sample is seeded
    err_sample = np.linalg.norm(decode_pq(codes, cb) - x, axis=1).mean()
    err_full = np.linalg.norm(decode_pq(full_codes, full_cb) - x, axis=1).mean()
    assert err_full <= err_sample < 1.15 * err_full
    # every point takes its nearest centroid of each codebook, sampled or not
    sub = x.reshape(4000, 16, 4)
    for j in (0, 7, 15):
        d2 = ((sub[:, j, None, :] - cb[j].astype(np.float32)[None]) ** 2).sum(-1)
        assert np.all(d2[np.arange(4000), codes[:, j]] <= d2.min(1) + 1e-6)


def test_encode_decode_dispatch_and_no_descriptors():
    rng = np.random.default_rng(2)
    x = unit_rows(rng, 300, 32)
    assert encode_descriptors(x, "float16")["descriptors"].dtype == np.float16
    st = encode_descriptors(x, "int8")
    assert set(st) == {"descriptors", "descriptor_scale"}
    assert decode_descriptors(st, "int8", 32).dtype == np.float32
    st = encode_descriptors(x, "pq", pq_subvectors=8)
    assert set(st) == {"descriptors", "descriptor_codebooks"} and st["descriptors"].shape == (300, 8)
    # a dimension 16 does not divide: the largest divisor below it (40-d: 10 sub-vectors of 4)
    x40 = unit_rows(rng, 300, 40)
    st = encode_descriptors(x40, "pq")
    assert st["descriptors"].shape == (300, 10) and decode_descriptors(st, "pq", 40).shape == (300, 40)
    assert stored_bytes_per_point("pq", 40) == 10 and stored_bytes_per_point("pq", 64) == 16
    assert encode_descriptors(unit_rows(rng, 50, 7), "pq")["descriptors"].shape == (50, 7)
    for enc in ("float16", "int8", "pq"):
        empty = encode_descriptors(np.zeros((10, 0)), enc)
        assert decode_descriptors(empty, enc, 0).shape == (10, 0)
        # a descriptor-free map loaded lazily (the ablation's coordinates-only row) is rows of nothing
        lazy = DescriptorRows(empty, enc, 0)
        assert lazy[np.arange(3)].shape == (3, 0) and np.asarray(lazy).shape == (10, 0)
    with pytest.raises(PramError, match="unknown descriptor encoding"):
        encode_descriptors(x, "int4")


@pytest.mark.parametrize("encoding", ["float16", "int8", "pq"])
def test_map_save_load_each_encoding(tmp_path, encoding):
    rng = np.random.default_rng(3)
    m = make_map(rng, P=600, D=64)
    m.descriptors = unit_rows(rng, 600, 64).astype(np.float16)
    m.landmarks_id = "abc"
    encode_map_descriptors(m, encoding)
    path = save_map(m, tmp_path / "map.h5")
    r = load_map(path)
    assert r.descriptor_encoding == encoding and r.map_id == m.map_id
    # what the localizer matches on is exactly what the builder saw after encoding
    assert np.array_equal(np.asarray(r.descriptors, np.float32), np.asarray(m.descriptors, np.float32)[
        np.argsort(m.point_landmark, kind="stable")])
    assert compute_map_id(r) == r.map_id  # the id is a function of the stored (encoded) form
    with h5py.File(path) as f:
        assert f.attrs["version"] == (1 if encoding == "float16" else 2)
        assert f["descriptors"].dtype == {"float16": np.float16, "int8": np.int8, "pq": np.uint8}[encoding]
    # re-saving the loaded map keeps the codes (no re-training of the codebooks)
    save_map(r, tmp_path / "again.h5")
    assert load_map(tmp_path / "again.h5").map_id == m.map_id


@pytest.mark.parametrize("encoding", ["float16", "int8", "pq"])
def test_lazy_descriptor_rows_equal_the_decoded_ones_and_localize_the_same(tmp_path, encoding):
    """A map loaded with lazy_descriptors holds the codes only: any rows it gives are the decoded map's
    (float32), np.asarray decodes all of them, and a localizer over it finds the same pose with the same
    inliers as one over the decoded map."""
    from pram.quantization import DescriptorRows
    m = encode_map_descriptors(synthetic_map(), encoding)
    path = save_map(m, tmp_path / "map.h5")
    eager, lazy = load_map(path), load_map(path, lazy_descriptors=True)
    rows = lazy.descriptors
    assert isinstance(rows, DescriptorRows) and rows.shape == eager.descriptors.shape and len(rows) == len(eager.xyz)
    full = np.asarray(eager.descriptors, np.float32)
    ids = np.array([5, 0, 5, len(full) - 1, 17])
    assert rows[ids].dtype == np.float32 and np.array_equal(rows[ids], full[ids])
    assert np.array_equal(rows[np.zeros(0, np.int64)], full[:0])
    assert np.array_equal(np.asarray(rows, np.float32), full)
    if encoding != "float16":
        assert rows.nbytes * 3 < full.nbytes
    assert load_map(save_map(lazy, tmp_path / "again.h5")).map_id == eager.map_id  # saves as the eager map
    R, t = query_pose()
    feats, labels = synthetic_query(eager, R, t)
    prob = one_hot_probs(labels, eager.num_landmarks)
    a = make_localizer(eager, feats, prob).localize_features(feats, CAM)
    b = make_localizer(lazy, feats, prob).localize_features(feats, CAM)
    assert a.success and b.success
    assert a.num_inliers == b.num_inliers and np.allclose(a.R, b.R) and np.allclose(a.t, b.t)


def test_lazy_rows_refuse_codes_out_of_range(tmp_path):
    from pram.quantization import DescriptorRows
    st = encode_descriptors(unit_rows(np.random.default_rng(6), 300, 32), "pq", pq_subvectors=8)
    st["descriptor_codebooks"] = st["descriptor_codebooks"][:, :4]
    with pytest.raises(PramError, match="refers to centroid"):
        DescriptorRows(st, "pq", 32)


def test_encodings_change_the_map_id_and_size_but_not_the_recognizer_key(tmp_path):
    rng = np.random.default_rng(4)
    base = make_map(rng, P=3000, D=64)
    base.descriptors = unit_rows(rng, 3000, 64).astype(np.float16)
    base.landmarks_id = "landmarks-key"
    legacy_id = compute_map_id(base)
    maps, sizes = {}, {}
    for enc in ("float16", "int8", "pq"):
        m = encode_map_descriptors(dataclasses.replace(base), enc)
        save_map(m, tmp_path / f"{enc}.h5")
        maps[enc] = load_map(tmp_path / f"{enc}.h5")
        sizes[enc] = (tmp_path / f"{enc}.h5").stat().st_size
    assert maps["float16"].map_id == legacy_id  # float16 maps keep the id they had before encodings
    assert len({m.map_id for m in maps.values()}) == 3
    assert {m.recognizer_key for m in maps.values()} == {"landmarks-key"}
    assert sizes["pq"] < sizes["int8"] < sizes["float16"]
    assert sizes["float16"] - sizes["int8"] >= 0.9 * 3000 * 64  # one byte a dimension saved


def test_damaged_codes_and_stale_store(tmp_path):
    rng = np.random.default_rng(5)
    m = make_map(rng, P=300, D=32)
    encode_map_descriptors(m, "int8")
    path = save_map(m, tmp_path / "map.h5")
    assert_edit_and_removal_detected(path, "descriptor_scale", lambda d: d.__setitem__(0, 5.0))
    with h5py.File(path, "a") as f:
        f.attrs["descriptor_encoding"] = "int3"
    with pytest.raises(PramError, match="unknown descriptor encoding"):
        load_map(path)
    # descriptors edited after encoding: saved from the edited values, not the stale codes
    m.descriptors = np.zeros_like(m.descriptors)
    m.map_id = compute_map_id(m)
    r = load_map(save_map(m, tmp_path / "edited.h5"))
    assert np.all(r.descriptors == 0) and r.map_id == m.map_id


def test_localizer_on_an_int8_map_matches_the_float16_one():
    m16 = synthetic_map()
    R, t = query_pose()
    feats, labels = synthetic_query(m16, R, t)
    prob = one_hot_probs(labels, m16.num_landmarks)
    m8 = encode_map_descriptors(dataclasses.replace(m16), "int8")
    assert m8.descriptors.dtype == np.float32
    results = {}
    for name, m in (("float16", m16), ("int8", m8)):
        r = make_localizer(m, feats, prob).localize_features(feats, CAM)
        assert r.success, (name, r.reason)
        dt = np.linalg.norm(-r.R.T @ r.t + R.T @ t)
        assert dt < 0.02, name
        results[name] = r
    assert abs(results["int8"].num_inliers - results["float16"].num_inliers) <= 0.05 * results["float16"].num_inliers


def test_cli_descriptor_flag_sets_the_map_option():
    from pram.cli import _config, build_parser
    args = build_parser().parse_args(["map", "DS", "--out", "W", "--descriptors", "int8"])
    assert _config(args).landmarks.descriptor_encoding == "int8"
    assert _config(build_parser().parse_args(["map", "DS", "--out", "W"])).landmarks.descriptor_encoding == \
        LandmarkConfig().descriptor_encoding
    with pytest.raises(SystemExit):
        build_parser().parse_args(["map", "DS", "--out", "W", "--descriptors", "int4"])


def test_nearest_centroids_in_blocks_equal_one_block(monkeypatch):
    import pram.quantization as q
    rng = np.random.default_rng(11)
    x, c = rng.normal(size=(1000, 8)).astype(np.float32), rng.normal(size=(16, 8)).astype(np.float32)
    whole = q._nearest(x, c)
    monkeypatch.setattr(q, "NEAREST_BLOCK_ROWS", 7)
    assert np.array_equal(q._nearest(x, c), whole)
    d2 = ((x[:, None].astype(np.float64) - c[None].astype(np.float64)) ** 2).sum(-1)
    assert np.mean(whole == d2.argmin(1)) > 0.99
