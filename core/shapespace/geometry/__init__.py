"""Ground-floor geometry shared by the fit and the evaluation (it imports only `errors` and `threads`).

* :mod:`~shapespace.geometry.surface`: area-uniform sampling of triangles, face cross products, vertex normals;
* :mod:`~shapespace.geometry.triangles`: exact point-triangle distances (:class:`Triangles`,
  :class:`TriangleDistance`, :func:`surface_distance`);
* :mod:`~shapespace.geometry.point_errors`: per-point errors in correspondence and their summary
  (:func:`error_stats`, :func:`landmark_distance`, :func:`vertex_to_vertex`);
* :mod:`~shapespace.geometry.polygons`: polygon index arrays split into triangle fans;
* :mod:`~shapespace.geometry.arrays`: the input checks they share.

Importing the package imports none of them (numpy and scipy load with the module that needs them).
"""
