"""Map building, the reference 3D models of `pram map` (WORK/features.h5, matches.h5, sfm/).

build.py           build_reference_models: features, pairs, matches and a model per scene
reconstruction.py  pairs from poses, matching, geometric verification, triangulation with known poses
sfm.py             SfM of images without poses (retrieval + sequential pairs, incremental or global mapper)
scale.py           an SfM model scaled to a known distance (`--scale`)
"""
