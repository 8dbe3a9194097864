"""The shared vocabulary of sonarmap: key expressions, wire messages, API models, grid spec, codecs.

This package imports no other local package; services and clients import it.
"""
