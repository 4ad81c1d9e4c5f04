"""Procedural motions and simulated captures, for the tests, the benchmarks, the demo and the shipped streams."""
