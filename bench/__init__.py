"""Benchmarks: `make bench` runs every `bench/bench_*.py`; each prints measured ratios."""
