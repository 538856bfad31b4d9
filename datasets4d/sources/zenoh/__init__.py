"""Live recording from robots over zenoh."""
