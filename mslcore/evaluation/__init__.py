"""The evaluation harness: the accuracy tables of BENCHMARKS.md (test sets, labeled real data,
metrics, classical baselines, curve scores) and the speed benchmark.

``detect`` and ``mslcore.training`` never import this package (import-linter contracts in
pyproject.toml say so).
"""
