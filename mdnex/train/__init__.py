"""Training of the bundled XYZ-Drive model (``mdnex train``); see docs/training.md."""

from mdnex.train.loop import TrainOptions, train

__all__ = ["TrainOptions", "train"]
