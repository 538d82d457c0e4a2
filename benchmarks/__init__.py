"""Benchmarks of jaxftc against NumPy, pure Python and python-control, and the baselines
(:mod:`benchmarks.baselines`) the tests use as an independent oracle.

Run from the repository root: ``python -m benchmarks.<script> [--quick]`` (see README.md here).
Not installed with jaxftc.
"""
