"""Shared utilities below every layer: plugin loading, hashing, geometry, colouring, compatibility shims."""
