"""Benchmarks (``make bench``): each ``bench/bench_*.py`` writes ``bench/results/*.json``."""
