"""Caption annotators: from episode metadata, and from a vision-language model (transformers, local weights).

A caption is a JSON record (text, the segment [start, end) it describes, and for the VLM a
structured part parsed from the model's answer), stored in every frame row of its segment
as a fixed-size zero-padded UTF-8 buffer (raw uint8, zlib), so windows of frames stack and
each frame knows its segment's caption. :func:`decode_caption` reads one back.
"""

from __future__ import annotations

import json
import os
import re
from typing import Any, ClassVar

import cv2
import numpy as np

from annotators.base import Annotator, AnnotatorError, EpisodeContext, import_transformers, torch_device

CAPTION_BYTES = 4096
CAPTION_OUT = {"caption": {"codec": "raw", "dtype": "uint8", "shape": [CAPTION_BYTES], "compress": True}}
DEFAULT_PROMPT = (
    "You see frames of a robot or human manipulation video. Answer with one JSON object: "
    '{"action": "<what the hand or gripper does>", "objects": ["<objects involved>"], '
    '"scene": "<where it happens>", "caption": "<one sentence>"}'
)


def encode_caption(record: dict[str, Any]) -> np.ndarray:
    """A caption record as a zero-padded uint8 buffer (long texts are shortened to fit)."""
    rec = dict(record)
    data = json.dumps(rec, ensure_ascii=False).encode()
    while len(data) > CAPTION_BYTES:  # shorten the free text, keep the record valid JSON
        rec["text"] = rec.get("text", "")[: max(0, len(rec.get("text", "")) - (len(data) - CAPTION_BYTES) - 16)] + "…"
        rec["structured"] = (
            rec.get("structured") if len(json.dumps(rec.get("structured"))) < CAPTION_BYTES // 2 else None
        )
        data = json.dumps(rec, ensure_ascii=False).encode()
    buf = np.zeros(CAPTION_BYTES, np.uint8)
    buf[: len(data)] = np.frombuffer(data, np.uint8)
    return buf


def decode_caption(buf: np.ndarray) -> dict[str, Any]:
    """The caption record of one frame's buffer."""
    raw = bytes(np.asarray(buf, np.uint8)).rstrip(b"\0")
    return json.loads(raw.decode()) if raw else {}


def parse_structured(text: str) -> dict[str, Any] | None:
    """The first JSON object in a model's answer, or None."""
    m = re.search(r"\{.*\}", text, re.S)
    if not m:
        return None
    try:
        obj = json.loads(m.group(0))
    except ValueError:
        return None
    return obj if isinstance(obj, dict) else None


class MetaCaption(Annotator):
    """Caption from the episode's task / instruction text, else from its source metadata."""

    name: ClassVar[str] = "caption.meta"
    kind: ClassVar[str] = "caption"
    version: ClassVar[str] = "1.0"
    description: ClassVar[str] = "captions from task / instruction / source metadata"
    model_id: ClassVar[str] = "metadata"
    frame_inputs: ClassVar[tuple[str, ...]] = ()
    outputs: ClassVar[dict[str, dict]] = CAPTION_OUT
    params: ClassVar[dict[str, Any]] = {"fields": "instruction,language_instruction,task_description,description"}
    batch_size: ClassVar[int] = 256

    def caption(self, episode: dict[str, Any], meta: dict[str, Any]) -> dict[str, Any]:
        """The episode's caption record (text and where it came from)."""
        if (episode.get("task") or "").strip():
            return {"text": episode["task"].strip(), "source": "task"}
        for key in [f.strip() for f in self.p["fields"].split(",") if f.strip()]:
            value = meta.get(key)
            if isinstance(value, str) and value.strip():
                return {"text": value.strip(), "source": f"meta.{key}"}
        who = {"human": "a person", "robot": f"a {episode.get('robot_type') or 'robot'}", "sim": "a simulated robot"}
        agent = who.get(episode.get("embodiment"), "an agent")
        text = f"{agent} in episode {episode.get('name')!r} from {episode.get('source')}"
        return {"text": text, "source": "source"}

    def process(self, batch: dict[str, np.ndarray], ctx: EpisodeContext) -> dict[str, np.ndarray]:
        """The episode's caption record, repeated for every frame of the batch."""
        rec = {**self.caption(ctx.episode, ctx.meta), "segment": [0, ctx.num_frames]}
        buf = encode_caption(rec)
        return {"caption": np.stack([buf] * ctx.count)}


class VlmCaption(Annotator):
    """Structured captions per segment from a vision-language model (transformers, local folder).

    Tested with Qwen3-VL (any processor + AutoModelForImageTextToText that takes a video or
    a list of images with a chat template works). The prompt and generation parameters are
    parameters, so they are recorded in the provenance.
    """

    name: ClassVar[str] = "caption.vlm"
    kind: ClassVar[str] = "caption"
    version: ClassVar[str] = "1.0"
    description: ClassVar[str] = "structured segment captions from a local vision-language model"
    outputs: ClassVar[dict[str, dict]] = CAPTION_OUT
    params: ClassVar[dict[str, Any]] = {
        "weights": "",
        "segment": 81,
        "frames": 8,
        "max_side": 448,
        "visual": "video",
        "prompt": DEFAULT_PROMPT,
        "max_new_tokens": 128,
        "temperature": 0.0,
        "top_p": 1.0,
        "device": "auto",
    }
    weights_param: ClassVar[str | None] = "weights"

    def validate(self) -> None:
        """Check segment, frames and visual."""
        if self.p["segment"] < 1 or self.p["frames"] < 1:
            raise AnnotatorError("caption.vlm: segment and frames must be >= 1")
        if self.p["visual"] not in ("video", "images"):
            raise AnnotatorError(f"caption.vlm: visual must be video or images, got {self.p['visual']!r}")
        self.batch_size = self.p["segment"]  # one process() call per segment

    def variant_label(self) -> str | None:
        """The weights folder's name and the non-default parameters (a custom prompt shows as 'prompt')."""
        saved = dict(self.p)
        self.p["weights"], self.p["prompt"] = "", DEFAULT_PROMPT
        try:
            label = super().variant_label()
        finally:
            self.p = saved
        name = os.path.basename(os.path.normpath(saved["weights"])) if saved["weights"] else ""
        if saved["prompt"] != DEFAULT_PROMPT:
            label = "-".join(x for x in (label, "prompt") if x)  # the exact prompt is in the hash
        return "-".join(x for x in (name, label) if x) or None

    def weights_hint(self) -> str:
        """What the weights folder must hold."""
        return "a transformers folder with config.json, weights and the processor files, e.g. Qwen3-VL-2B-Instruct"

    def model_info(self) -> dict[str, Any]:
        """Provenance, with the architecture from the weights' config.json as the model id."""
        info = super().model_info()
        try:
            with open(os.path.join(info["weights"], "config.json")) as f:
                cfg = json.load(f)
            info["model_id"] = ",".join(cfg.get("architectures") or [cfg.get("model_type", "?")])
        except (OSError, ValueError):
            info["model_id"] = "?"
        return info

    def setup(self) -> None:
        """Load the processor and model from the local weights folder."""
        import_transformers()
        from transformers import AutoModelForImageTextToText, AutoProcessor

        path = self.weights_path()
        try:
            self.processor = AutoProcessor.from_pretrained(path, local_files_only=True)
            model = AutoModelForImageTextToText.from_pretrained(path, local_files_only=True)
        except Exception as e:
            raise AnnotatorError(
                f"caption.vlm: cannot load a vision-language model from {path}: {str(e).splitlines()[0]}"
            ) from None
        self.device = torch_device(self.p["device"])
        self.model = model.eval().to(self.device)

    def frames_of(self, rgb: np.ndarray) -> tuple[list[int], list[np.ndarray]]:
        """Evenly spaced frames of a segment (an even count: video models pair frames), resized."""
        n = len(rgb)
        idx = sorted(set(np.linspace(0, n - 1, min(self.p["frames"], n)).round().astype(int).tolist()))
        if self.p["visual"] == "video" and len(idx) % 2:
            idx.append(idx[-1])
        h, w = rgb.shape[1:3]
        s = min(1.0, self.p["max_side"] / max(h, w))
        size = (max(28, int(w * s)), max(28, int(h * s)))
        return idx, [cv2.resize(rgb[i], size, interpolation=cv2.INTER_AREA) for i in idx]

    def generate(self, frames: list[np.ndarray]) -> str:
        """The model's answer to the prompt about these frames."""
        import torch

        visual = [{"type": "video"}] if self.p["visual"] == "video" else [{"type": "image"}] * len(frames)
        messages = [{"role": "user", "content": visual + [{"type": "text", "text": self.p["prompt"]}]}]
        text = self.processor.apply_chat_template(messages, add_generation_prompt=True, tokenize=False)
        if self.p["visual"] == "video":
            try:
                inputs = self.processor(
                    text=[text],
                    videos=[np.stack(frames)],
                    return_tensors="pt",
                    videos_kwargs={"do_sample_frames": False},
                )
            except (TypeError, ValueError):
                inputs = self.processor(text=[text], videos=[np.stack(frames)], return_tensors="pt")
        else:
            inputs = self.processor(text=[text], images=frames, return_tensors="pt")
        inputs = inputs.to(self.device)
        sample = self.p["temperature"] > 0
        gen = {"max_new_tokens": self.p["max_new_tokens"], "do_sample": sample}
        if sample:
            gen.update(temperature=self.p["temperature"], top_p=self.p["top_p"])
        with torch.inference_mode():
            out = self.model.generate(**inputs, **gen)
        return self.processor.batch_decode(out[:, inputs["input_ids"].shape[1] :], skip_special_tokens=True)[0].strip()

    def process(self, batch: dict[str, np.ndarray], ctx: EpisodeContext) -> dict[str, np.ndarray]:
        """One structured caption for the segment of the batch, repeated for its frames."""
        rgb = batch["rgb"][: ctx.count]
        idx, frames = self.frames_of(rgb)
        answer = self.generate(frames)
        rec = {
            "text": answer,
            "structured": parse_structured(answer),
            "segment": [ctx.start, ctx.start + ctx.count],
            "frames": [ctx.start + i for i in idx],
            "source": "vlm",
        }
        buf = encode_caption(rec)
        return {"caption": np.stack([buf] * ctx.count)}
