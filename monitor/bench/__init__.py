"""Benchmarks: they print figures and never fail a build on a timing."""
