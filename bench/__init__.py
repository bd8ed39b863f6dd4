"""Benchmarks: one module per benchmark, each printing a ratio against a baseline measured in the same run."""
