"""lampflow: a lighting inventory of a building from a recorded survey.

The engine (``lampflow.engine``, ``lampflow.cache``, ``lampflow.pipeline``) runs the
stages declared in ``pipeline.yaml``; stage functions live in ``lampflow.stages``.
"""
__version__ = "0.1.0"
