"""Reference world-model and policy trainers that consume the loaders.

    from trainers.config import load_config, tiny_config
    from trainers.loop import train, load_world_model, load_policy
    res = train(tiny_config("world-model"), "/data/ds", "runs/wm", eval_data="/data/held-out")
    res.losses, res.evaluation            # per-step losses; depth AbsRel/δ1, flow AEPE, RGB PSNR/SSIM

Modules: schema (the config dataclasses and the three-phase schedule), config (configs from
JSON/YAML and dicts, validation, the tiny configs), blocks (patch embeddings, 3D RoPE,
branch blocks, joint cross-modal attention), world_model (tri-branch flow-matching
transformer), geometry (GEM-4D training-only head), policy (flow-matching action head on a
CNN or world-model features), text (download-free caption embedding), data (loader batches
-> model inputs), factory (models, optimizer, schedule, model files), distributed (process
group, DDP), rng (RNG states, per-step noise), loop (training, checkpoints, exact resume),
checkpoint (atomic files), evaluate (held-out metrics), demo (`d4d demo`'s few steps).
Submodules import torch; importing this package does not.
"""
