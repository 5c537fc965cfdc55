"""Localization by sparse landmark recognition (paper Algorithm 1).

base.py       LocalizationResult and BaseLocalizer, shared with the hierarchical method
localizer.py  Localizer: PRAM's Algorithm 1 (recognition, ranking, verification, refinement)
matching.py   landmark-wise 2D-3D matching
pose.py       RANSAC + non-linear refinement (one RansacConfig)
refine.py     refinement with co-visible landmarks; radius_search.py its C inner loop
tracker.py    Tracker: frame-to-frame localization of a sequence; sequence.py `pram track`
"""
