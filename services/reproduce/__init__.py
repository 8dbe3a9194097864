"""Reproductions of published results with the simulator and the mapper (see ``min1997``)."""
