from .training import TrainingSet  # noqa: F401
