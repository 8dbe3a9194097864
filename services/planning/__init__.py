"""Path planning on the maps (issue #5). Pure library code: no HTTP, no zenoh.

Global planning: costmap.py builds an inflated Nav2-style ``Costmap`` from a log-odds grid (exact
Euclidean distance transform in kernels_costmap.py); astar.py plans 8-connected least-cost paths on it
(kernels_astar.py). vfh.py steers locally, topology.py keeps the topological route graph. errors.py holds
the planning errors the API maps to problem responses.
"""
