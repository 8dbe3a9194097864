"""Errors of the ROS import.

BagError: a bag cannot be opened or read at all (the command says so and exits with status 2).
Everything else wrong with a bag (a reading without a mount, a NaN range, an unknown message type) is
not an error: it is skipped and counted in the import's summary.
"""


class BagError(Exception):
    """A bag cannot be opened or read."""
