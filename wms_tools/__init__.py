"""Tooling around the graph: launcher internals, MCAP recording and replay, reports, benchmarks."""
