"""The Dask worker plugin that carries the model (imported only once dask.distributed imports)."""
from __future__ import annotations

import secrets
import tempfile
from pathlib import Path

from distributed import WorkerPlugin

from ..errors import one_line
from .run import cap_process_threads


class ModelPlugin(WorkerPlugin):
    """Carries a model file's bytes to each worker and loads the model there once."""

    def __init__(self, data: bytes, threads: int = 1):
        self.data = data
        self.threads = threads
        self.model = None
        self.error = None

    def setup(self, worker=None):
        from ..store import load_model
        cap_process_threads(self.threads)
        folder = getattr(worker, "local_directory", None) or tempfile.gettempdir()
        path = Path(folder) / f"shapespace-model-{secrets.token_hex(6)}.npz"
        try:
            path.write_bytes(self.data)
            self.model = load_model(path)
        except Exception as exc:
            self.error = f"worker could not load the model: {one_line(exc)}"
        finally:
            try:
                path.unlink()
            except OSError:
                pass
        self.data = None             # the scheduler keeps its own copy for new workers

    def teardown(self, worker=None):
        cap_process_threads(None)
        self.model = None
