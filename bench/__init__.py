"""Benchmarks (installed as m23d.bench; `m23d bench` runs bench/runtime.py)."""
