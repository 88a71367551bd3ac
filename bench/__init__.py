"""Benchmarks (`make bench`). Each prints figures and a ratio against a reference measured in the same run."""
