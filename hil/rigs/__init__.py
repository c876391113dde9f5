"""Rigs: the peers around one real program process, for its process tests and benchmarks."""
