"""The training harness: generated CAD shapes with exact labels, simulated scans, training,
thresholds and calibration, ensembles.

``detect`` never imports this package (an import-linter contract in pyproject.toml says so): the
runtime loads a trained checkpoint and nothing of how it was made.
"""
