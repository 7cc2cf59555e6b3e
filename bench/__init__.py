"""Benchmarks: scripts that print numbers (``python -m bench.NAME``); nothing here asserts on time."""
