"""Benchmarks (scripts, not timed tests): ``python -m benchmarks.solvers``."""
