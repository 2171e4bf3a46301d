"""Benchmarks run by `efrs bench`: one module each, each with `run(quick: bool) -> list[BenchResult]`."""
