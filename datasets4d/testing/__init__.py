"""Helpers the tests and benchmarks use to write real inputs: bags, MCAP files, zenoh publishers."""
