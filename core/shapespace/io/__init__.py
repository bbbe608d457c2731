"""File input/output: meshes, scans (converted to mm) and landmarks."""
from .landmarks import read_landmarks, write_landmarks
from .meshes import error_colors, read_mesh, read_ply_vertex_data, write_ply
from .scans import Scan, read_scan, read_vtk

__all__ = [
    "read_mesh", "read_ply_vertex_data", "write_ply", "error_colors",
    "Scan", "read_scan", "read_vtk",
    "read_landmarks", "write_landmarks",
]
