"""Planning an annotate run: the annotators' instances, their resolved inputs, their order and result names.

Inputs resolve as ``depth=auto`` -> this run's producer, else the frames' own depth, else the
newest stored depth annotation, else a default producer added to the run (a missing flow adds
``flow.dis``). Stages come out in dependency order (scene flow after depth and flow), each
named ``NAME`` or ``NAME@LABEL``; a parameter set that differs from the stored one gets a new
name beside it. Both engines run the same plan.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import annotators.base
from annotators.base import (
    FRAMES_KINDS,
    SOURCE_AUTO,
    SOURCE_FRAMES,
    SOURCE_NONE,
    AnnotatorError,
    SkipEpisode,
    param_hash,
)
from datasets4d.core.dataset import Dataset
from datasets4d.errors import D4DError
from datasets4d.format.card import code_version, now_iso

#: Annotator that produces a kind when a plan needs it and nothing provides it.
DEFAULT_PRODUCERS = {"flow": "flow.dis", "sceneflow": "sceneflow"}


@dataclass(eq=False)
class Stage:
    """One annotator of a run: its instance, result name, hash and provenance."""

    annotator: Any  # annotators.base.Annotator
    name: str = ""
    param_hash: str = ""
    provenance: dict[str, Any] = field(default_factory=dict)
    skip_reason: str = ""  # the whole stage is skipped (e.g. no depth anywhere)
    auto_added: bool = False

    @property
    def plugin(self) -> str:
        """The annotator's plugin name (e.g. ``flow.dis``)."""
        return self.annotator.name

    def resolved_params(self) -> dict[str, Any]:
        """Parameters with every input resolved: what annotate_episode needs."""
        return {**self.annotator.p, **self.annotator.inputs}


def split_params(params: dict[str, Any], plugins: list[str]) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    """Split ``{"flow.dis.preset": "fast", "device": "cpu"}`` into per-plugin and plain parameters."""
    per: dict[str, dict[str, Any]] = {}
    plain: dict[str, Any] = {}
    for key, value in params.items():
        owner, _, short = key.rpartition(".")
        if owner and owner in plugins:
            per.setdefault(owner, {})[short] = value
        elif owner and "." in owner:
            raise D4DError(f"parameter {key}: {owner} is not among the annotators of this run ({', '.join(plugins)})")
        else:
            plain[key] = value
    return per, plain


def plan(ds: Dataset, names: list[str], params: dict[str, Any] | None = None) -> list[Stage]:
    """Stages in run order for annotators `names` on `ds` (dependencies resolved and added)."""
    planner = _Planner(ds, names, params)
    for n in planner.wanted:
        planner.resolve(n)
    order = _drop_unused(planner.order)
    stray = sorted(set(planner.per) - {s.plugin for s in order})
    if stray:
        raise AnnotatorError(f"parameters for {', '.join(stray)}, which this run does not include; add it to --with")
    unused = set(planner.plain) - planner.used_plain
    if unused:
        run = ", ".join(s.plugin for s in order)
        raise AnnotatorError(f"parameter(s) {', '.join(sorted(unused))} match no annotator of this run ({run})")
    return order


def _drop_unused(order: list[Stage]) -> list[Stage]:
    """Remove added dependencies that no runnable stage reads (their consumer was skipped)."""
    while True:
        used = {v for s in order if not s.skip_reason for v in s.annotator.inputs.values()}
        unused = [s for s in order if s.auto_added and (s.skip_reason or s.name not in used)]
        if not unused:
            return order
        order = [s for s in order if s not in unused]


class _Unavailable(Exception):
    """A required input exists nowhere: the stage is skipped with this message."""


class _Planner:
    """The state of one plan: the stages made so far, the run order, the stages being resolved."""

    def __init__(self, ds: Dataset, names: list[str], params: dict[str, Any] | None) -> None:
        self.ds = ds
        self.installed = annotators.base.load_annotators()  # looked up per plan: the registry may change
        self.wanted = list(dict.fromkeys(names))
        for n in self.wanted:
            annotators.base.get_annotator(n)  # unknown names fail before anything runs
        self.per, self.plain = split_params(dict(params or {}), list(self.installed))
        self.used_plain: set[str] = set()
        self.stages = {n: self.make(n) for n in self.wanted}
        self.order: list[Stage] = []
        self.visiting: set[str] = set()
        self.episodes = ds.episodes()

    def make(self, plugin: str) -> Stage:
        """A stage of `plugin` with its share of the run's parameters."""
        cls = self.installed[plugin]
        known = set(cls.params) | set(cls.sources)
        mine = {k: v for k, v in self.plain.items() if k in known}
        self.used_plain.update(mine)
        return Stage(cls(**{**mine, **self.per.get(plugin, {})}))

    def add(self, plugin: str) -> Stage:
        """Add `plugin` to the run as a dependency nobody asked for."""
        self.stages[plugin] = self.make(plugin)
        self.stages[plugin].auto_added = True
        return self.stages[plugin]

    def resolve(self, plugin: str) -> Stage:
        """Resolve the stage's inputs (resolving the stages it reads first), name it and append it to the order."""
        stage = self.stages[plugin]
        if stage in self.order or plugin in self.visiting:
            return stage
        self.visiting.add(plugin)
        ann = stage.annotator
        for key, src in ann.sources.items():
            try:
                ann.inputs[key] = self.input(plugin, key, src, ann.p[key])
            except _Unavailable as e:
                stage.skip_reason = str(e)
                break
        if not stage.skip_reason:
            try:
                ann.check_dataset(self.episodes)
            except SkipEpisode as e:
                stage.skip_reason = f"{plugin}: skipped: {e}"
        if not stage.skip_reason:
            _name_stage(self.ds, stage, [s.name for s in self.order])
        self.visiting.discard(plugin)
        self.order.append(stage)
        return stage

    def input(self, plugin: str, key: str, src: Any, value: str) -> str:
        """What input `key` (an ``annotators.base.Input``) of `plugin` reads: frames, none or an annotation name."""
        if value == SOURCE_NONE:
            if src.required:
                raise AnnotatorError(f"{plugin}: {key} is required (auto, frames or an annotation name)")
            return SOURCE_NONE
        if value == SOURCE_FRAMES:
            if src.kind not in FRAMES_KINDS:
                raise AnnotatorError(
                    f"{plugin}: {key}=frames: the frames table holds no {src.kind}; name an annotation"
                )
            if not self.frames_have(src.kind):
                raise _Unavailable(f"{plugin}: skipped: {self.ds.uri} has no {src.kind} in its frames ({key}=frames)")
            return SOURCE_FRAMES
        if value != SOURCE_AUTO:
            return self.named_input(plugin, key, src, value)
        return self.auto_input(plugin, src)

    def frames_have(self, kind: str) -> bool:
        """Whether some episode's frames carry `kind` themselves (depth or pose)."""
        flag = {"depth": "has_depth", "pose": "has_pose"}.get(kind)
        return bool(flag) and any(e.get(flag) for e in self.episodes)

    def named_input(self, plugin: str, key: str, src: Any, value: str) -> str:
        """An input named explicitly: a stage of this run, a plugin (added to the run) or a stored annotation."""
        for stage in self.stages.values():
            if stage.name == value or (stage.plugin == value and stage.annotator.kind == src.kind):
                return self.resolve(stage.plugin).name
        entry = self.ds.annotations().get(value)
        if entry is None and value in self.installed:  # a plugin name: run it (a no-op when its result exists)
            self.add(value)
            dep = self.resolve(value)
            if dep.skip_reason:
                raise _Unavailable(f"{plugin}: skipped: {dep.skip_reason}")
            return dep.name
        if entry is None:
            known = ", ".join(sorted(self.ds.annotations())) or "none"
            raise AnnotatorError(f"{plugin}: {key}={value}: no such annotation in {self.ds.uri} (has: {known})")
        if entry.get("kind") != src.kind or src.column not in entry.get("columns", {}):
            raise AnnotatorError(
                f"{plugin}: {key}={value} is a {entry.get('kind')} annotation with columns "
                f"{sorted(entry.get('columns', {}))}; need {src.kind} with column {src.column!r}"
            )
        return value

    def auto_input(self, plugin: str, src: Any) -> str:
        """``auto``: this run's producer > the frames' own > the newest stored annotation > a default producer."""
        for stage in list(self.stages.values()):
            if stage.annotator.kind == src.kind and stage.plugin != plugin and stage.plugin not in self.visiting:
                dep = self.resolve(stage.plugin)
                if not dep.skip_reason and src.column in dep.annotator.output_columns():
                    return dep.name
        if self.frames_have(src.kind):
            return SOURCE_FRAMES
        stored = [
            (e.get("provenance", {}).get("time", ""), n)
            for n, e in self.ds.annotations().items()
            if e.get("kind") == src.kind and src.column in e.get("columns", {})
        ]
        if stored:
            return max(stored)[1]
        return self.default_input(plugin, src)

    def default_input(self, plugin: str, src: Any) -> str:
        """The default producer of the input's kind, added to the run; none for an optional input."""
        producer = DEFAULT_PRODUCERS.get(src.kind)
        if producer and producer != plugin and src.required:
            if producer not in self.stages:
                self.add(producer)
            dep = self.resolve(producer)
            if dep.skip_reason:
                raise _Unavailable(dep.skip_reason)
            if src.column not in dep.annotator.output_columns():
                raise _Unavailable(
                    f"{plugin}: skipped: {dep.plugin} cannot give {src.column!r} here "
                    f"(object motion needs camera poses: none in the frames; add pose.kissicp)"
                )
            return dep.name
        if not src.required:
            return SOURCE_NONE
        hint = {"depth": "depth.stereo or depth.mono", "pose": "pose.kissicp"}.get(src.kind, f"a {src.kind} annotator")
        raise _Unavailable(
            f"{plugin}: skipped: {self.ds.uri} has no {src.kind} (none in its frames, no {src.kind} annotation); "
            f"add {hint} first, e.g. --with {hint.split()[0]},{plugin}"
        )


def _name_stage(ds: Dataset, stage: Stage, taken: list[str]) -> None:
    """Give the stage its annotation name, hash and provenance (a new name if parameters differ)."""
    ann = stage.annotator
    model = ann.model_info()
    stage.param_hash = param_hash(
        {
            "plugin": ann.name,
            "version": ann.version,
            "params": stage.resolved_params(),
            "weights_sha256": model.get("weights_sha256"),
            "columns": ann.output_columns(),
        }
    )
    label = ann.variant_label()
    base = ann.name if label is None else f"{ann.name}@{label}"
    candidates = [base, f"{base}-{stage.param_hash[:6]}" if "@" in base else f"{base}@{stage.param_hash[:8]}"]
    existing = ds.annotations()
    for name in candidates:
        entry = existing.get(name)
        if name in taken:
            continue
        if entry is None or entry.get("provenance", {}).get("param_hash") == stage.param_hash:
            stage.name = name
            break
    else:
        stage.name = f"{ann.name}@{stage.param_hash}"
    stage.provenance = {
        "plugin": ann.name,
        "version": ann.version,
        "parameters": ann.user_params(),
        "inputs": dict(ann.inputs),
        "param_hash": stage.param_hash,
        **model,
        "time": now_iso(),
        "code_version": code_version(),
        "engine": "local",
    }
