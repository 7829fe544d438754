"""Benchmarks, each runnable as ``python -m benchmarks.NAME ... --json`` (one JSON line)."""
