"""The annotator plugin interface and its registry (entry-point group ``datasets4d.annotators``).

An annotator declares what it reads (frames columns, and inputs that may come from the
frames table or from another annotation, such as depth), how many frames one output needs
(``window``: 1 = single frames, 2 = pairs t, t+1), its output columns with their codecs,
its parameters with defaults, and a version. It returns arrays; the engine
(:mod:`datasets4d.engine`) reads the windows, encodes and commits the results with
provenance. Annotators never touch storage.
"""

from __future__ import annotations

import abc
import hashlib
import json
import os
import re
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from datasets4d.errors import D4DError
from datasets4d.util.compat import register_torchvision_ops
from datasets4d.util.hashing import weights_sha256
from datasets4d.util.plugins import ANNOTATORS, Plugins, check_loaded, load

ENTRY_POINT_GROUP = ANNOTATORS
#: Values an input parameter (e.g. ``depth=``) takes besides an annotation name.
SOURCE_AUTO, SOURCE_FRAMES, SOURCE_NONE = "auto", "frames", "none"
#: Input kinds the `frames` table can supply itself.
FRAMES_KINDS = {"depth": "depth", "pose": "pose"}


class AnnotatorError(D4DError):
    """Unknown annotator, bad parameter, unusable input: one line the user can act on."""


class MissingWeights(AnnotatorError):
    """A learned annotator's weights are not where its parameters say."""


class SkipEpisode(Exception):
    """This episode cannot be annotated by this plugin (e.g. it has no depth); the reason says why."""


@dataclass(frozen=True)
class Input:
    """An input that comes from the frames table or from an annotation of `kind`.

    The annotator exposes it as a parameter of the same name (``auto`` by default); the
    engine resolves it to ``frames``, an annotation name or ``none`` and records the choice.
    """

    kind: str
    column: str  # column of an annotation of that kind (e.g. "depth", "flow", "object_motion")
    required: bool = True


@dataclass
class EpisodeContext:
    """Where a batch sits: the episode's row from the `episodes` table, camera, frame range."""

    episode: dict[str, Any]
    camera: str
    start: int
    count: int  # frames to produce outputs for (the batch may hold window - 1 more)
    num_frames: int

    @property
    def meta(self) -> dict[str, Any]:
        """The episode's `meta` JSON, parsed."""
        raw = self.episode.get("meta") or "{}"
        return json.loads(raw) if isinstance(raw, str) else dict(raw)


class Annotator(abc.ABC):
    """Base class of annotator plugins; subclasses set the class attributes and `process`.

    Lifecycle in a worker: ``__init__(**params)`` (cheap, validates), ``setup()`` once per
    process (loads models), then per (episode, camera): ``begin(ctx)``, ``process(batch, ctx)``
    per batch of frames in order, ``end(ctx)``.
    """

    name: ClassVar[str] = ""  # FAMILY.METHOD, e.g. "flow.dis"
    kind: ClassVar[str] = ""  # what it produces: flow, depth, sceneflow, pose, mask, caption
    version: ClassVar[str] = "1.0"
    description: ClassVar[str] = ""
    frame_inputs: ClassVar[tuple[str, ...]] = ("rgb",)  # frames columns read for the target camera
    sources: ClassVar[dict[str, Input]] = {}  # input parameters resolved by the engine
    window: ClassVar[int] = 1  # frames one output needs (2 = the pair t, t+1)
    outputs: ClassVar[dict[str, dict]] = {}  # column -> codec spec
    params: ClassVar[dict[str, Any]] = {}  # parameter defaults (their types are the parameter types)
    label_params: ClassVar[tuple[str, ...]] = ()  # parameters always named in the variant label
    batch_size: ClassVar[int] = 8  # frames per process() call
    model_id: ClassVar[str | None] = None  # what model/algorithm produced the outputs
    weights_param: ClassVar[str | None] = None  # parameter holding a local weights path (learned models)

    def __init__(self, **params: Any) -> None:
        defaults = {**self.params, **{k: SOURCE_AUTO for k in self.sources}}
        unknown = sorted(set(params) - set(defaults))
        if unknown:
            known = ", ".join(sorted(defaults)) or "none"
            raise AnnotatorError(f"{self.name}: unknown parameter(s) {', '.join(unknown)} (parameters: {known})")
        self.p: dict[str, Any] = {k: coerce(self.name, k, v, defaults[k]) for k, v in {**defaults, **params}.items()}
        self.inputs: dict[str, str] = {k: self.p[k] for k in self.sources}  # resolved by the engine
        self.validate()

    # ----- declaration helpers -----------------------------------------------------------------

    def validate(self) -> None:
        """Check parameter values (raise AnnotatorError); called by ``__init__``."""

    def output_columns(self) -> dict[str, dict]:
        """Output columns and codecs; may depend on the resolved inputs (e.g. no pose, no motion)."""
        return dict(self.outputs)

    def user_params(self) -> dict[str, Any]:
        """Parameters as given (input parameters unresolved), for labels and provenance."""
        return dict(self.p)

    def variant_label(self) -> str | None:
        """Short label naming this parameter set: ``NAME@LABEL``; None for plain defaults."""
        defaults = {**self.params, **{k: SOURCE_AUTO for k in self.sources}}
        parts = [str(self.p[k]) for k in self.label_params]
        parts += [f"{k}={self.p[k]}" for k in sorted(self.p) if k not in self.label_params and self.p[k] != defaults[k]]
        if not parts:
            return None
        label = re.sub(r"[^A-Za-z0-9._=+-]", "_", "-".join(parts))
        return label if len(label) <= 64 else hashlib.sha256(label.encode()).hexdigest()[:10]

    def model_info(self) -> dict[str, Any]:
        """Model id and, for learned models, the weights path and its sha256 (recorded in provenance)."""
        info: dict[str, Any] = {"model_id": self.model_id, "weights": None, "weights_sha256": None}
        if self.weights_param:
            path = self.weights_path()
            info.update(weights=path, weights_sha256=weights_sha256(path))
        return info

    def weights_path(self) -> str:
        """The local weights path, checked to exist (MissingWeights names it and how to provide it)."""
        path = str(self.p.get(self.weights_param or "", "") or "")
        how = f"pass --param {self.name}.{self.weights_param}=PATH ({self.weights_hint()})"
        if not path:
            raise MissingWeights(f"{self.name}: no weights given; {how}")
        if not os.path.exists(path):
            raise MissingWeights(f"{self.name}: weights not found at {path}; {how}")
        return path

    def weights_hint(self) -> str:
        """What a weights path must hold, for error messages."""
        return "a local file or folder"

    # ----- what to read ----------------------------------------------------------------------

    def check_dataset(self, episodes: list[dict[str, Any]]) -> None:
        """Raise SkipEpisode when no episode of the dataset can be annotated (e.g. no depth anywhere)."""

    def check_episode(self, ctx_episode: dict[str, Any], covered: dict[str, set[int]]) -> None:
        """Raise SkipEpisode when this episode cannot be annotated; `covered`: annotation -> episodes."""
        for key, src in self.sources.items():
            value = self.inputs[key]
            if value == SOURCE_NONE:
                continue
            if value == SOURCE_FRAMES:
                flag = {"depth": "has_depth", "pose": "has_pose"}[src.kind]
                if not ctx_episode.get(flag):
                    if src.required:
                        raise SkipEpisode(f"episode {ctx_episode['episode']} has no {src.kind} in its frames")
            elif ctx_episode["episode"] not in covered.get(value, set()):
                if src.required:
                    raise SkipEpisode(f"annotation {value} does not cover episode {ctx_episode['episode']}")

    def target_cameras(self, episode: dict[str, Any]) -> list[str]:
        """Cameras of the episode that get output rows (all by default)."""
        return list(episode["cameras"])

    def reads(self, episode: dict[str, Any], camera: str) -> dict[str, tuple[str, str]]:
        """Batch key -> (camera, column to read with Dataset.read_window)."""
        out = {c: (camera, c) for c in self.frame_inputs}
        for key in self.sources:
            col = self.source_column(key)
            if col is not None and not self._source_missing(key, episode):
                out[key] = (camera, col)
        return out

    def source_column(self, key: str) -> str | None:
        """The read_window column of a resolved input (``depth`` or ``depth.stereo/depth``)."""
        value, src = self.inputs[key], self.sources[key]
        if value == SOURCE_NONE:
            return None
        if value == SOURCE_FRAMES:
            return FRAMES_KINDS[src.kind]
        return f"{value}/{src.column}"

    def _source_missing(self, key: str, episode: dict[str, Any]) -> bool:
        src = self.sources[key]
        if self.inputs[key] == SOURCE_FRAMES:
            return not episode.get({"depth": "has_depth", "pose": "has_pose"}[src.kind])
        return False

    # ----- work ------------------------------------------------------------------------------

    def setup(self) -> None:
        """Load models or other costly state, once per process."""

    def begin(self, ctx: EpisodeContext) -> None:
        """Start of an (episode, camera): reset per-episode state (e.g. odometry)."""

    @abc.abstractmethod
    def process(self, batch: dict[str, np.ndarray], ctx: EpisodeContext) -> dict[str, np.ndarray]:
        """Arrays [ctx.count, ...] per output column for frames ctx.start .. ctx.start + ctx.count.

        `batch` holds the `reads()` keys for ctx.count frames, plus the next frame when the
        window is 2 and the episode has one (``len(batch[k]) == ctx.count + 1``).
        """

    def end(self, ctx: EpisodeContext) -> None:
        """End of an (episode, camera)."""


class PairAnnotator(Annotator):
    """An annotator whose output for frame t needs frames t and t+1 (flow, scene flow)."""

    window: ClassVar[int] = 2

    def process(self, batch: dict[str, np.ndarray], ctx: EpisodeContext) -> dict[str, np.ndarray]:
        """Outputs of each frame of the batch from its pair (t, t+1); `last_frame` where t+1 is missing."""
        outs: dict[str, list[np.ndarray]] = {c: [] for c in self.output_columns()}
        n_have = len(next(iter(batch.values())))
        for i in range(ctx.count):
            if i + 1 < n_have:
                res = self.process_pair(
                    {k: v[i] for k, v in batch.items()}, {k: v[i + 1] for k, v in batch.items()}, ctx.start + i
                )
            else:
                res = self.last_frame({k: v[i] for k, v in batch.items()})
            for c in outs:
                outs[c].append(res[c])
        return {c: np.stack(v) for c, v in outs.items()}

    def process_pair(self, a: dict[str, np.ndarray], b: dict[str, np.ndarray], t: int) -> dict[str, np.ndarray]:
        """Outputs of frame t from the inputs of frames t (a) and t+1 (b)."""
        raise NotImplementedError

    def last_frame(self, a: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Outputs of an episode's last frame (no successor: everything invalid)."""
        raise NotImplementedError


# ----- parameters --------------------------------------------------------------------------------


def coerce(plugin: str, key: str, value: Any, default: Any) -> Any:
    """Convert a parameter value (often a CLI string) to the type of its default."""
    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
        s = str(value).strip().lower()
        if s in ("1", "true", "yes", "on"):
            return True
        if s in ("0", "false", "no", "off"):
            return False
        raise AnnotatorError(f"{plugin}: parameter {key} must be true or false, got {value!r}")
    try:
        if isinstance(default, int):
            return int(value)
        if isinstance(default, float):
            return float(value)
    except (TypeError, ValueError):
        raise AnnotatorError(f"{plugin}: parameter {key} must be a {type(default).__name__}, got {value!r}") from None
    return str(value) if value is not None else ""


def param_hash(payload: dict[str, Any]) -> str:
    """Stable short hash of a parameter set (and anything else that changes the outputs)."""
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:16]


# ----- registry ----------------------------------------------------------------------------------


def load_annotators() -> Plugins:
    """Installed annotator plugins by name, from the ``datasets4d.annotators`` entry points."""
    return load(ENTRY_POINT_GROUP, Annotator, name_attr="name")


def get_annotator(name: str) -> type[Annotator]:
    """The annotator class registered under `name`; AnnotatorError listing the known ones."""
    found = load_annotators()
    if name not in found:
        check_loaded(found, name)
        raise AnnotatorError(f"unknown annotator {name!r} (installed: {', '.join(sorted(found)) or 'none'})")
    return found[name]


def torch_device(choice: str) -> str:
    """'auto' -> cuda when present, else cpu; otherwise the given device string."""
    import torch

    if choice == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return choice


def import_transformers() -> Any:
    """`transformers`, offline, with its warnings and download progress bars off (models load from local paths).

    transformers imports torchvision when present, so the torchvision operator shim of
    datasets4d.util.compat is registered first (see ENVIRONMENT.md).
    """
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
    register_torchvision_ops()
    import transformers

    transformers.logging.set_verbosity_error()
    transformers.logging.disable_progress_bar()
    return transformers
