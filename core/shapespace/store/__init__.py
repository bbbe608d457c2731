"""Models the software manages: a per-user store of named models, built from ICT-FaceKit.

* :mod:`~shapespace.store.catalog`: where the store is (``SHAPESPACE_HOME``, else the
  platform's user data folder), what it holds, and names resolved to model files
  (``shapespace.load_model("ict-local")``);
* :mod:`~shapespace.store.build`: the default models (``ict-global``, ``ict-local``, both
  with the whole head) trained from an ICT-FaceKit source into the store;
* :mod:`~shapespace.store.download`: the ICT-FaceKit files they are built from, fetched at a
  pinned commit and checked against their SHA-256.
"""
from .build import DEFAULT_MODELS, build_models, ict_source, licence_text
from .catalog import (MODEL_LABELS, StoredModel, display_label, home, is_model_name, list_models, load_model,
                      models_folder, resolve_model, sources_folder)

__all__ = ["home", "models_folder", "sources_folder", "StoredModel", "list_models", "resolve_model",
           "load_model", "is_model_name", "display_label", "MODEL_LABELS", "DEFAULT_MODELS", "build_models",
           "ict_source", "licence_text", "download_source"]


def __getattr__(name):
    if name == "download_source":          # urllib loads only when downloading
        from .download import download_source
        return download_source
    raise AttributeError(f"module 'shapespace.store' has no attribute {name!r}")
