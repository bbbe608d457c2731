"""shapespace: statistical 3D shape spaces of human faces."""
__version__ = "0.1.0"
