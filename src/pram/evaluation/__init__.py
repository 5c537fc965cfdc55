"""Evaluation against the ground truth (never imported by the localizer).

metrics.py  pose errors, recalls, METRICS.json's accuracy part, `pram evaluate`
align.py    a similarity from a map's mapping-image centres to the GT (`pram evaluate --align`)
"""
