"""The training loop shared by the world model and the policy: phases, checkpoints, exact resume, DDP.

Exactness: every source of randomness is either restored or re-derived. The flow-matching
noise of step g on rank r comes from a generator seeded with (seed, g, r), so it does not
depend on how the run was split; the model, optimizer, scheduler, the global RNG states of
every rank and the loader's position are in the checkpoint. Training N steps, stopping,
resuming and training N more gives the same losses and parameters as 2N steps straight.

Distributed: under torchrun (WORLD_SIZE > 1) the loop joins the process group (gloo on
CPU, nccl on GPUs) and wraps the model in DDP; the loaders split each global batch by
RANK / WORLD_SIZE, and rank 0 writes checkpoints and metrics.
"""

from __future__ import annotations

import json
import math
import os
import random
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import torch
from torch import nn

from trainers.checkpoint import check_compatible, load_checkpoint, save_checkpoint, write_atomic
from trainers.config import PhaseConfig, TrainConfig, config_from_dict
from trainers.data import make_loader, prepare_policy, prepare_world_model
from trainers.errors import CheckpointError, TrainerError, TrainingDiverged
from trainers.policy import Policy
from trainers.world_model import TriBranchWorldModel

CHECKPOINT = "checkpoints/last.pt"
MODEL = "model.pt"
METRICS = "metrics.jsonl"


@dataclass
class TrainResult:
    """What a run leaves: where, how far, the per-step losses of this process, and evaluation."""

    out: Path
    step: int
    losses: list[float] = field(default_factory=list)
    checkpoint: Path | None = None
    model_path: Path | None = None
    evaluation: dict[str, Any] | None = None
    model: nn.Module | None = field(default=None, repr=False)  # the trained model (training form, on its device)

    def to_dict(self) -> dict[str, Any]:
        return {
            "out": str(self.out),
            "step": self.step,
            "final_loss": self.losses[-1] if self.losses else None,
            "checkpoint": str(self.checkpoint) if self.checkpoint else None,
            "model": str(self.model_path) if self.model_path else None,
            "evaluation": self.evaluation,
        }


# ----- distributed -------------------------------------------------------------------------------------


def _dist():
    import torch.distributed as dist

    return dist


def setup_distributed() -> tuple[int, int, torch.device]:
    """(rank, world size, device); joins the process group when torchrun started several processes."""
    dist = _dist()
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    rank, world = (dist.get_rank(), dist.get_world_size()) if dist.is_initialized() else (0, 1)
    if torch.cuda.is_available():
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)) % torch.cuda.device_count())
        torch.cuda.set_device(device)
    else:
        device = torch.device("cpu")
    return rank, world, device


def _all_mean(x: float, world: int, device: torch.device) -> float:
    if world == 1:
        return x
    t = torch.tensor([x], dtype=torch.float64, device=device)
    _dist().all_reduce(t)
    return float(t.item()) / world


def _gather(obj: Any, world: int) -> list[Any]:
    if world == 1:
        return [obj]
    out: list[Any] = [None] * world
    _dist().all_gather_object(out, obj)
    return out


# ----- randomness --------------------------------------------------------------------------------------


def step_generator(seed: int, step: int, rank: int, device: torch.device) -> torch.Generator:
    """The noise generator of one step on one rank, a pure function of (seed, step, rank)."""
    g = torch.Generator(device=device)
    g.manual_seed((seed * 1_000_003 + step) * 1009 + rank + 1)
    return g


def rng_state() -> dict[str, Any]:
    """This process's global RNG states, as tensors and plain values (weights_only-loadable)."""
    np_state = np.random.get_state()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": [
            np_state[0],
            torch.from_numpy(np_state[1].astype(np.int64)),
            int(np_state[2]),
            int(np_state[3]),
            float(np_state[4]),
        ],
        "python": random.getstate(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n[0], n[1].numpy().astype(np.uint32), n[2], n[3], n[4]))
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state(state["cuda"])


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


# ----- schedule ------------------------------------------------------------------------------------


def phase_at(phases: list[PhaseConfig], step: int) -> int:
    """Index of the phase that step `step` belongs to."""
    start = 0
    for i, ph in enumerate(phases):
        if ph.steps is None or step < start + ph.steps:
            return i
        start += ph.steps
    return len(phases) - 1


def lr_factor(cfg: TrainConfig, step: int) -> float:
    """Linear warm-up, then constant or cosine decay to min_lr_ratio."""
    o = cfg.optim
    warm = min(1.0, (step + 1) / max(1, o.warmup_steps))
    if o.schedule == "constant":
        return warm
    t = min(1.0, max(0.0, (step - o.warmup_steps) / max(1, o.decay_steps)))
    return warm * (o.min_lr_ratio + (1 - o.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * t)))


def make_optimizer(
    model: nn.Module, cfg: TrainConfig
) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LambdaLR]:
    """AdamW (weight decay on matrices only) over every parameter: phases switch requires_grad, and
    parameters without a gradient are skipped by AdamW, so one optimizer serves every phase.
    """
    o = cfg.optim
    decay = [p for n, p in model.named_parameters() if p.ndim >= 2]
    other = [p for n, p in model.named_parameters() if p.ndim < 2]
    opt = torch.optim.AdamW(
        [{"params": decay, "weight_decay": o.weight_decay}, {"params": other, "weight_decay": 0.0}],
        lr=o.lr,
        betas=tuple(o.betas),
    )
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(cfg, s))
    return opt, sched


# ----- models --------------------------------------------------------------------------------------------


class Objective(nn.Module):
    """The training loss as a module's forward, so DDP's gradient hooks see it."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, prep: dict[str, Any], gen: torch.Generator):
        return self.model.flow_matching_loss(prep, gen)


def load_world_model(path: str | Path) -> TriBranchWorldModel:
    """A trained world model from a run folder (its model.pt) or a model.pt / checkpoint file."""
    p = Path(path)
    if p.is_dir():
        p = p / MODEL if (p / MODEL).exists() else p / CHECKPOINT
    state = load_checkpoint(p)
    if state.get("kind") != "world-model":
        raise CheckpointError(f"{p}: holds a {state.get('kind')} model, not a world model")
    cfg = config_from_dict(state["config"], str(p))
    cfg.model.geometry.enabled = False  # the inference model never has the geometry head
    model = TriBranchWorldModel(cfg.model)
    weights = {k: v for k, v in state["model"].items() if not k.startswith("geometry.")}
    model.load_state_dict(weights)
    model.clip_len = cfg.data.clip_len  # type: ignore[attr-defined]
    model.data_cfg = cfg.data  # type: ignore[attr-defined]  # its normalisation, for policies on its features
    return model.eval()


def build_model(cfg: TrainConfig, dims: dict[str, int]) -> nn.Module:
    """The model a config describes; `dims` holds the action/state sizes a policy reads from the data."""
    if cfg.kind == "world-model":
        return TriBranchWorldModel(cfg.model)  # type: ignore[arg-type]
    wm = None
    if cfg.model.backbone == "world_model":  # type: ignore[union-attr]
        wm = load_world_model(cfg.model.world_model)  # type: ignore[union-attr]
        if list(wm.cfg.branches) != list(cfg.model.inputs):  # type: ignore[union-attr]
            raise TrainerError(
                f"policy inputs {cfg.model.inputs} must equal the world model's branches {wm.cfg.branches}"
            )
        for key in ("size", "depth_max", "flow_scale"):  # the features only mean something in the world model's units
            mine, theirs = getattr(cfg.data, key), getattr(wm.data_cfg, key)  # type: ignore[attr-defined]
            if mine != theirs:
                raise TrainerError(
                    f"policy data.{key} {mine} differs from the world model's {theirs} ({cfg.model.world_model})"
                )  # type: ignore[union-attr]
    return Policy(cfg.model, cfg.data, dims["action"], dims.get("state", 0), wm)  # type: ignore[arg-type]


def prepare(batch: dict[str, Any], cfg: TrainConfig, device: torch.device) -> dict[str, Any]:
    return prepare_world_model(batch, cfg, device) if cfg.kind == "world-model" else prepare_policy(batch, cfg, device)


def batch_dims(prep: dict[str, Any]) -> dict[str, int]:
    """Action / state sizes of a prepared policy batch (world models need none)."""
    dims = {}
    if "actions" in prep:
        dims["action"] = int(prep["actions"].shape[-1])
    if "state" in prep:
        dims["state"] = int(prep["state"].shape[-1])
    return dims


def policy_statistics(
    loader, cfg: TrainConfig, device: torch.device
) -> tuple[dict[str, int], torch.Tensor, torch.Tensor | None]:
    """Action/state sizes and samples from the first `norm_batches` batches; the loader is rewound after.

    Under DDP each rank reads its share; DDP's initial broadcast makes rank 0's statistics everyone's.
    """
    p = cfg.model
    start = loader.state_dict()
    actions, states, dims = [], [], {}
    for i, batch in enumerate(loader):
        prep = prepare_policy(batch, cfg, device)
        dims = batch_dims(prep)
        actions.append(prep["actions"][~prep["is_pad"]])
        if "state" in prep:
            states.append(prep["state"])
        if i + 1 >= p.norm_batches:  # type: ignore[union-attr]
            break
    loader.load_state_dict(start)
    if not actions:
        raise TrainerError(
            "the loader yields no batch: the dataset holds fewer clips than one global batch "
            "(lower data.batch_size or data.clip_len)"
        )
    return dims, torch.cat(actions), torch.cat(states) if states else None


def endless(loader) -> Iterator[dict[str, Any]]:
    """Batches across epochs; an error if two passes in a row yield nothing (the data is too small)."""
    empty = 0
    while True:
        n = 0
        for batch in loader:
            n += 1
            yield batch
        empty = empty + 1 if n == 0 else 0
        if empty >= 2:
            raise TrainerError(
                "the loader yields no batch: the dataset holds fewer clips than one global batch "
                "(lower data.batch_size or data.clip_len)"
            )


# ----- the loop ------------------------------------------------------------------------------------------


def train(
    cfg: TrainConfig,
    data: str,
    out: str | Path,
    *,
    resume: bool = False,
    eval_data: str | None = None,
    progress: bool = True,
    on_step: Callable[[int, dict[str, Any]], None] | None = None,
) -> TrainResult:
    """Train `cfg` on dataset `data` into folder `out` (checkpoints, metrics.jsonl, model.pt, eval.json).

    resume: continue from out/checkpoints/last.pt (it must come from the same config).
    eval_data: a dataset of held-out episodes evaluated at the end (or data.eval_episodes of `data`).
    on_step(step, info): called after every optimizer step with info = {"batch", "loss", "model", "phase"}.
    """
    rank, world, device = setup_distributed()
    out = Path(out)
    ckpt_path = out / CHECKPOINT
    if not resume and ckpt_path.exists():
        raise CheckpointError(
            f"{out} already holds a run ({CHECKPOINT}); pass --resume to continue it or choose another --out"
        )
    state = None
    if resume:
        state = load_checkpoint(ckpt_path)
        check_compatible(ckpt_path, state, cfg.kind, cfg.fingerprint_dict())
    seed_everything(cfg.seed + rank)

    loader = make_loader(data, cfg, episodes=cfg.data.episodes, state=state["loader"] if state else None)
    stats = None
    if state is not None:
        dims = dict(state["dims"])
    elif cfg.kind == "policy":
        dims, *stats = policy_statistics(loader, cfg, device)
    else:
        dims = {}
    model = build_model(cfg, dims).to(device)
    if stats is not None and isinstance(model, Policy):
        model.fit_normalizers(*stats)
    batches = endless(loader)
    opt, sched = make_optimizer(model, cfg)
    start = 0
    if state is not None:
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        start = int(state["step"])
        if len(state["rng"]) == world:
            set_rng_state(state["rng"][rank])
        else:
            warnings.warn(f"checkpoint from {len(state['rng'])} process(es), now {world}: global RNG states reseeded")
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        write_atomic(out / "config.json", json.dumps(cfg.to_dict(), indent=1).encode())
        _truncate_metrics(out / METRICS, start)

    losses: list[float] = []
    phase_idx = -1
    objective: nn.Module = Objective(model)
    bar = _progress(cfg, start, enabled=progress and rank == 0)
    t_last, n_since = time.time(), 0
    try:
        for step in range(start, cfg.steps):
            if phase_at(cfg.model.phases, step) != phase_idx:
                phase_idx = phase_at(cfg.model.phases, step)
                objective = _enter_phase(model, cfg.model.phases[phase_idx], world, device)
            batch = next(batches)
            prep = prepare(batch, cfg, device)
            model.train()
            loss, logs = objective(prep, step_generator(cfg.seed, step, rank, device))
            mean_loss = _all_mean(float(loss.detach()), world, device)
            if not math.isfinite(mean_loss):
                raise TrainingDiverged(
                    f"step {step}: loss is {mean_loss} (lr {sched.get_last_lr()[0]:.3g}); training diverged: lower optim.lr "
                    f"or check the data; {'the last good checkpoint is ' + str(ckpt_path) if ckpt_path.exists() else 'no checkpoint was written'}"
                )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            gnorm = _clip(model, cfg.optim.grad_clip)
            lr = sched.get_last_lr()[0]
            opt.step()
            sched.step()
            losses.append(float(loss.detach()))
            n_since += len(prep["caption"])
            if on_step is not None:
                on_step(
                    step,
                    {"batch": batch, "loss": losses[-1], "model": model, "phase": cfg.model.phases[phase_idx].name},
                )
            done = step + 1
            if rank == 0 and (done % cfg.log_every == 0 or done == cfg.steps or step == start):
                now = time.time()
                rec = {
                    "step": done,
                    "loss": mean_loss,
                    "lr": lr,
                    "grad_norm": gnorm,
                    "phase": cfg.model.phases[phase_idx].name,
                    **logs,
                    "samples_per_s": n_since * world / max(now - t_last, 1e-9),
                    "time": now,
                }
                t_last, n_since = now, 0
                with open(out / METRICS, "a") as f:
                    f.write(json.dumps(rec) + "\n")
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{mean_loss:.4f}", phase=cfg.model.phases[phase_idx].name, refresh=False)
            if done % cfg.ckpt_every == 0 or done == cfg.steps:
                _save(ckpt_path, cfg, model, opt, sched, loader, done, dims, rank, world, data)
    finally:
        if bar is not None:
            bar.close()

    result = TrainResult(out=out, step=max(start, cfg.steps), losses=losses, checkpoint=ckpt_path, model=model)
    if rank == 0:
        result.model_path = out / MODEL
        save_inference_model(result.model_path, cfg, model, dims)
    if eval_data or cfg.data.eval_episodes:
        from trainers.evaluate import evaluate

        result.evaluation = evaluate(
            model, cfg, eval_data or data, episodes=None if eval_data else cfg.data.eval_episodes, device=device
        )
        if rank == 0:
            write_atomic(out / "eval.json", json.dumps(result.evaluation, indent=1).encode())
    return result


def _enter_phase(model: nn.Module, phase: PhaseConfig, world: int, device: torch.device) -> nn.Module:
    """Set requires_grad for the phase; (re)wrap in DDP, which registers hooks for trainable parameters only."""
    model.set_phase(phase)
    objective = Objective(model)
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        objective = DDP(objective, device_ids=[device] if device.type == "cuda" else None)
    return objective


def _clip(model: nn.Module, max_norm: float) -> float:
    params = [p for p in model.parameters() if p.grad is not None]
    if not params:
        return 0.0
    if max_norm > 0:
        return float(torch.nn.utils.clip_grad_norm_(params, max_norm))
    return float(torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(p.grad) for p in params])))


def _save(
    path: Path,
    cfg: TrainConfig,
    model: nn.Module,
    opt,
    sched,
    loader,
    step: int,
    dims: dict[str, int],
    rank: int,
    world: int,
    data: str,
) -> None:
    rngs = _gather(rng_state(), world)  # every rank takes part; rank 0 writes
    if rank != 0:
        return
    save_checkpoint(
        path,
        {
            "kind": cfg.kind,
            "config": cfg.to_dict(),
            "fingerprint_config": cfg.fingerprint_dict(),
            "step": step,
            "model": model.state_dict(),
            "optimizer": opt.state_dict(),
            "scheduler": sched.state_dict(),
            "rng": rngs,
            "loader": loader.state_dict(),
            "dims": dims,
            "world_size": world,
            "data": str(data),
        },
    )


def save_inference_model(path: Path, cfg: TrainConfig, model: nn.Module, dims: dict[str, int]) -> None:
    """model.pt: config + weights for inference (a world model without its training-only geometry head)."""
    if isinstance(model, TriBranchWorldModel):
        model = model.inference_copy()
    save_checkpoint(
        path, {"kind": cfg.kind, "config": cfg.to_dict(), "model": model.state_dict(), "dims": dims, "inference": True}
    )


def load_policy(path: str | Path) -> tuple[Policy, TrainConfig]:
    """A trained policy (and its config) from a run folder or model.pt."""
    p = Path(path)
    if p.is_dir():
        p = p / MODEL
    state = load_checkpoint(p)
    if state.get("kind") != "policy":
        raise CheckpointError(f"{p}: holds a {state.get('kind')} model, not a policy")
    cfg = config_from_dict(state["config"], str(p))
    model = build_model(cfg, state["dims"])
    model.load_state_dict(state["model"])
    return model.eval(), cfg  # type: ignore[return-value]


def _truncate_metrics(path: Path, step: int) -> None:
    """Keep only records up to `step` (a resumed run rewrites what came after its checkpoint)."""
    if not path.exists():
        return
    keep = [line for line in path.read_text().splitlines() if line.strip() and json.loads(line).get("step", 0) <= step]
    write_atomic(path, ("\n".join(keep) + "\n" if keep else "").encode())


def _progress(cfg: TrainConfig, start: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(
        total=cfg.steps,
        initial=start,
        desc=f"train {cfg.kind}",
        unit="step",
        file=sys.stderr,
        disable=None,
        dynamic_ncols=True,
    )
