"""Landmark map (paper Sec. 3.1-3.2): point filter, ground plane, clustering, descriptors, VRFs, pruning.

build.py builds the map (build_landmark_map); filter.py, ground.py, cluster.py, covisibility.py, vrf.py,
prune.py and descriptors.py are its steps; viz.py draws it.
"""
