"""Per-episode summaries and mergeable sketches, computed at ingest and annotate (merged by datasets4d.analysis)."""
