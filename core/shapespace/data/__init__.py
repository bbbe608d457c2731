"""Training sets: registered meshes, ICT-FaceKit import, synthetic faces."""
from .sources import from_meshes, load_training_set  # noqa: F401
from .training import TrainingSet  # noqa: F401
