"""Source plugins: each turns one kind of input (URI) into episodes of synchronized frames."""

from datasets4d.format.records import AnnotationSpec, EpisodeData, FrameData
from datasets4d.sources.base import Source, load_sources, resolve_source

__all__ = ["AnnotationSpec", "EpisodeData", "FrameData", "Source", "load_sources", "resolve_source"]
