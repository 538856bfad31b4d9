"""Build randomly initialised models of real architectures, fully offline, saved like a hub checkpoint.

They exercise the learned annotators end to end (loading from a local folder, batching,
provenance) where no pretrained weights can be downloaded; their outputs are noise.
``size="small"`` builds the compute-equivalent of the published small model, for throughput.
"""

from __future__ import annotations

from pathlib import Path

from annotators.base import import_transformers
from datasets4d.util.compat import register_torchvision_ops

#: Depth Anything V2 Small (ViT-S/14 backbone, DPT head) and a tiny variant for tests.
DEPTH_ANYTHING_SIZES = {
    "tiny": dict(
        backbone=dict(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64),
        reassemble_hidden_size=32,
        neck_hidden_sizes=[8, 16, 32, 32],
        fusion_hidden_size=16,
        head_hidden_size=8,
    ),
    "small": dict(
        backbone=dict(hidden_size=384, num_hidden_layers=12, num_attention_heads=6, intermediate_size=1536),
        reassemble_hidden_size=384,
        neck_hidden_sizes=[48, 96, 192, 384],
        fusion_hidden_size=64,
        head_hidden_size=32,
    ),
}


def depth_anything(path: str | Path, size: str = "tiny", depth_type: str = "relative", seed: int = 0) -> str:
    """A random DepthAnythingForDepthEstimation saved at `path` (config.json + model.safetensors)."""
    import_transformers()
    import torch
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation

    s = DEPTH_ANYTHING_SIZES[size]
    layers = s["backbone"]["num_hidden_layers"]
    stages = [f"stage{i}" for i in (range(1, 5) if layers == 4 else (3, 6, 9, 12))]  # DA-V2 taps layers 3, 6, 9, 12
    backbone = dict(
        model_type="dinov2",
        patch_size=14,
        image_size=518,
        out_features=stages,
        reshape_hidden_states=False,
        **s["backbone"],
    )
    cfg = DepthAnythingConfig(
        backbone_config=backbone,
        reassemble_hidden_size=s["reassemble_hidden_size"],
        neck_hidden_sizes=s["neck_hidden_sizes"],
        fusion_hidden_size=s["fusion_hidden_size"],
        head_hidden_size=s["head_hidden_size"],
        depth_estimation_type=depth_type,
        max_depth=20,
    )
    torch.manual_seed(seed)
    DepthAnythingForDepthEstimation(cfg).save_pretrained(str(path))
    return str(path)


SPECIAL_TOKENS = [
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|image_pad|>",
    "<|video_pad|>",
]
CHAT_TEMPLATE = (
    "{% for m in messages %}<|im_start|>{{ m['role'] }}\n{% for c in m['content'] %}"
    "{% if c['type'] == 'video' %}<|vision_start|><|video_pad|><|vision_end|>"
    "{% elif c['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>{% else %}{{ c['text'] }}{% endif %}"
    "{% endfor %}<|im_end|>\n{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)


def qwen3_vl(path: str | Path, corpus: list[str] | None = None, seed: int = 0) -> str:
    """A random Qwen3-VL (~0.2 M parameters) with a byte-level BPE tokenizer trained on `corpus`, saved at `path`.

    Saves the model, the tokenizer, the image/video processors and the chat template, so
    AutoProcessor / AutoModelForImageTextToText load it with local_files_only.
    """
    import_transformers()
    import torch
    from transformers import (
        Qwen2VLImageProcessor,
        Qwen3VLForConditionalGeneration,
        Qwen3VLProcessor,
        Qwen3VLVideoProcessor,
    )

    tokenizer = _bpe_tokenizer(corpus or ["a gripper pushes the red cube towards the blue box", "user assistant"])
    processor = Qwen3VLProcessor(
        image_processor=Qwen2VLImageProcessor(
            patch_size=16, merge_size=2, temporal_patch_size=2, min_pixels=32 * 32, max_pixels=128 * 128
        ),
        video_processor=Qwen3VLVideoProcessor(patch_size=16, merge_size=2, temporal_patch_size=2),
        tokenizer=tokenizer,
        chat_template=CHAT_TEMPLATE,
    )
    torch.manual_seed(seed)
    Qwen3VLForConditionalGeneration(_qwen3_vl_config(tokenizer)).save_pretrained(str(path))
    processor.save_pretrained(str(path))
    return str(path)


def _bpe_tokenizer(corpus: list[str]):
    """A byte-level BPE tokenizer (400 tokens and the Qwen special tokens) trained on `corpus`."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=400, special_tokens=SPECIAL_TOKENS, initial_alphabet=pre_tokenizers.ByteLevel.alphabet()
    )
    tok.train_from_iterator(corpus, trainer)
    return PreTrainedTokenizerFast(
        tokenizer_object=tok, eos_token="<|im_end|>", pad_token="<|endoftext|>", chat_template=CHAT_TEMPLATE
    )


def _qwen3_vl_config(tokenizer):
    """The tiny Qwen3-VL architecture (2 text layers, 2 vision blocks) for this tokenizer's vocabulary."""
    from transformers import Qwen3VLConfig

    ids = {s: tokenizer.convert_tokens_to_ids(s) for s in SPECIAL_TOKENS}
    return Qwen3VLConfig(
        text_config=dict(
            vocab_size=tokenizer.vocab_size + 8,
            hidden_size=64,
            intermediate_size=128,
            num_hidden_layers=2,
            num_attention_heads=4,
            num_key_value_heads=2,
            head_dim=16,
            rope_parameters={"rope_type": "default", "rope_theta": 10000.0, "mrope_section": [2, 3, 3]},
        ),
        vision_config=dict(
            depth=2,
            hidden_size=32,
            intermediate_size=64,
            num_heads=2,
            patch_size=16,
            spatial_merge_size=2,
            temporal_patch_size=2,
            out_hidden_size=64,
            num_position_embeddings=64,
            deepstack_visual_indexes=[0],
        ),
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
    )


def raft(path: str | Path, arch: str = "raft_small", seed: int = 0) -> str:
    """A random torchvision RAFT state dict saved at `path` (.pth), the format flow.torch loads."""
    register_torchvision_ops()  # the torchvision operator shim
    import torch
    from torchvision.models import optical_flow

    torch.manual_seed(seed)
    torch.save(getattr(optical_flow, arch)(weights=None).state_dict(), str(path))
    return str(path)
