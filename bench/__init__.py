"""Benchmarks of `pvp4real bench NAME`: each measures one part against its target (docs/benchmarks.md)."""
