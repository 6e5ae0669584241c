"""Test support shared by the suite and the benchmarks: fake-device collectors, synthetic
records, simulated scenarios with undeclared effects, reference (oracle) implementations."""
