"""Sparse landmark recognition (paper Sec. 3.3): model, training samples, training, precision."""
from .model import Recognizer, count_parameters, load_recognizer, recognizer_config, save_recognizer  # noqa: F401
from .labels import LabelledPoints, labelled_points  # noqa: F401
from .precision import aggregate_precision, recognition_precision  # noqa: F401
from .samples import Sample, TrainingData, load_reference_samples, training_data  # noqa: F401
from .train import loss_weights, train_recognizer, weighted_cross_entropy  # noqa: F401
