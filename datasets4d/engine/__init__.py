"""Execution engines: ``local`` (datasets4d.annotate / datasets4d.ingest) and ``ray`` (a Ray cluster).

Both run the same plugins through the same per-episode functions and commit through
:func:`datasets4d.writer.commit_tables`, so they write the same rows. Ray is imported
only inside the ray engine's functions.
"""

ENGINES = ("local", "ray")
