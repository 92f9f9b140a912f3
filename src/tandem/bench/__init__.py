"""Benchmarks (run by ``tandem bench``; never part of the tests)."""
