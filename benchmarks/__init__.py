"""Benchmarks: each ``bench_*.py`` module has ``main(argv) -> dict`` that prints its figures,
with a baseline run in the same process and the ratio between them."""
