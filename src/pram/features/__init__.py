"""Local features: one Extractor / Matcher interface, implementations picked by name from a registry.

A new extractor or matcher is a class implementing features.base.Extractor / Matcher, registered below
as "module:Class" (imported only when picked, so an unused one costs nothing).
"""
from __future__ import annotations

import importlib

from .. import PramError
from ..config import FeatureConfig, MatcherConfig
from .base import Extractor, Matcher

EXTRACTORS = {
    "xfeat": "pram.features.xfeat:XFeatExtractor",
    "aliked": "pram.features.aliked:AlikedExtractor",
    "sift": "pram.features.sift:SiftExtractor",
}
MATCHERS = {
    "lighterglue": "pram.features.xfeat:LighterGlueMatcher",
    "lightglue": "pram.features.aliked:LightGlueMatcher",
    "nn": "pram.features.sift:NearestNeighborMatcher",
}
DEFAULT_MATCHER = {"xfeat": "lighterglue", "aliked": "lightglue", "sift": "nn"}


def _load(registry: dict[str, str], name: str, what: str) -> type:
    if name not in registry:
        raise PramError(f"unknown {what} {name!r}; choose from {', '.join(registry)}")
    module, cls = registry[name].split(":")
    return getattr(importlib.import_module(module), cls)


def extractor_class(name: str) -> type[Extractor]:
    """The Extractor class of a name (its `name` and `descriptor_dim`, without loading a model)."""
    return _load(EXTRACTORS, name, "features")


def get_extractor(cfg: FeatureConfig, device=None) -> Extractor:
    cls = extractor_class(cfg.name)
    ext = cls(max_keypoints=cfg.max_keypoints, detection_threshold=cfg.detection_threshold,
              resize_max=cfg.resize_max, device=device)
    ext.keypoint_density = cfg.keypoint_density
    ext.min_keypoints = cfg.min_keypoints
    return ext


def matcher_name(features: str, cfg: MatcherConfig) -> str:
    return cfg.name or DEFAULT_MATCHER.get(features, "nn")


def get_matcher(features: str, cfg: MatcherConfig, device=None) -> Matcher:
    return _load(MATCHERS, matcher_name(features, cfg), "matcher").from_config(cfg, features, device)
