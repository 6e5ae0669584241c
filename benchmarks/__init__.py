"""Benchmarks that print figures (``make bench``). Not part of the installed product."""
