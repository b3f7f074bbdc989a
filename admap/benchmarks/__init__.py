"""Benchmark harnesses (the scripts in benchmarks/ are their command lines)."""
