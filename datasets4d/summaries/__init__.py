"""Per-episode summaries, mergeable sketches, and dataset statistics merged from them."""
