"""The hierarchical baseline (HM): VLAD retrieval + 2D-2D matching + 2D-3D lifting + PnP, as hloc does.

hierarchical.py  HierarchicalLocalizer, a BaseLocalizer (retrieval in pram.retrieval)
run.py           `pram baseline`: the reference models, then the HM over the queries
"""
