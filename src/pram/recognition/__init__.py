"""Sparse landmark recognition (paper Sec. 3.3).

model.py      the transformer (Recognizer, thread-safe predict), checkpoints
labels.py     the map's labelled 3D points and the labelling rule (training and evaluation)
samples.py    training samples and augmented views
train.py      train_recognizer
precision.py  precision@1 on query keypoints (evaluation only)
"""
