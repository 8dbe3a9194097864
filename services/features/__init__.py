"""Geometric features extracted from sonar returns (docs/algorithms.md §7).

- ``lines``: wall line segments by the Hough transform over sonar arcs (``LineExtractor``, ``WallSegment``,
  ``segments_to_geojson``); library code, called by the mapper.
- ``kernels_hough``: its private numba kernels (arc voting, isolation filter, peak search).
"""
