"""Training loops for scene reconstruction: the VoteNet detector, the shape prior, and its weak supervision.

All three share the completion loop's habits (``train.completion``): a frozen ``*TrainConfig`` dataclass read
from the ``[train]`` table of a TOML file (``[model]`` for the network's config), CPU by default and CUDA when
present, DDP through torchrun's environment variables (``run.dist_setup``), resumable ``last.pt``
checkpoints that carry the model config (so ``load_*`` rebuilds a model from the file alone), a tqdm bar and a
``train_log.csv``.

- :func:`train_detector`: VoteNet on ``data.scenes.SceneShards``. Each step draws scenes, keeps a random subset
  of ``num_points`` points, augments points and boxes alike (flip about the x and / or y axis, rotation about z,
  uniform scale), appends the height above the floor (``scene_decode.height_above_floor``) and computes the one
  FPS outside the network (``scene_decode.fps_indices``).
- :func:`train_shape_prior`: the ResPointNet + CBN prior on procedural furniture (``synth.furniture``). Each
  shape's SDF samples are generated once into a pool (``pool_factor`` times the per-step counts) cached under
  ``out_dir/sdf_cache`` and resampled every step: 2048 surface points as the encoder input, 1024 near-surface
  and 1024 uniform queries with sign targets. At the end every training shape is encoded; the per-class means
  go into the model's ``class_means`` buffer and all embeddings into ``embeddings.pt`` (the random targets of
  the weak supervision).
- :func:`train_weak`: the decoder (the whole prior) is frozen; the frozen detector runs once over the training
  scenes, its detections (objectness > ``score_threshold`` after per-class NMS) are grouped (1.0 m around the
  centre, ``pipelines.scene_objects.group_object_points``) and aligned to the unit box, and an encoder is
  trained with L_ret (``losses.shape_prior.retrieval_loss``) to the class-mean embedding of the detected class
  (``target="mean"``) or to a random training embedding of that class, redrawn each step (``"random"``).
  ``variant="pe"`` fine-tunes a copy of the prior's encoder; ``"sp"`` trains a new
  ``nets.skip_propagation.SkipPropagationEncoder`` that also reads the detector's proposal feature. Classes
  come from the detector; no ground-truth box, label or shape of the scenes is read.

Shapes: B batch, N points, K boxes, M query points, C embedding width, C_f proposal feature width.
"""

from __future__ import annotations

import copy
import csv
import json
import math
import os
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn

from model_core.data.scenes import SceneShards
from model_core.losses.shape_prior import retrieval_loss, sign_loss
from model_core.losses.votenet import VoteNetLossConfig, collate_targets, scene_targets, votenet_loss
from model_core.nets.shape_prior import ResPointNetEncoder, ShapePrior, ShapePriorConfig
from model_core.nets.skip_propagation import SkipPropagationConfig, SkipPropagationEncoder
from model_core.nets.votenet import VoteNet, VoteNetConfig
from model_core.pipelines.scene_decode import (
    VOTENET_NMS_IOU,
    decode_boxes,
    detector_input,
    select_detections,
    subsample_indices,
)
from model_core.pipelines.scene_objects import group_object_points
from model_core.synth.furniture import CLASSES
from model_core.train import checks
from model_core.train.run import continue_log, dist_setup, resume, rng_states, save_atomic

# ----------------------------------------------------------------------------------------------------------
# configs


@dataclass(frozen=True)
class DetectorTrainConfig:
    steps: int = 600
    batch_size: int = 4  # scenes per step (per process)
    lr: float = 1e-3  # VoteNet: Adam 1e-3, x0.1 at 80/120/160 of 180 epochs
    lr_decay: float = 0.1
    decay_at: tuple[int, ...] = (400, 520)  # steps at which lr is multiplied by lr_decay
    weight_decay: float = 0.0
    heading_cls_weight: float = 0.1  # VoteNet's 0.1; more makes the 12-bin heading classifier learn in short runs
    num_points: int = 16384  # random subset per scene and step (VoteNet: 40k on ScanNet, 20k on SUN RGB-D)
    use_color: bool = False  # append rgb / 255 (then the model needs in_features = 4)
    flip: bool = True  # random flip about the x axis (y -> -y) and, independently, the y axis (x -> -x)
    rotation: float = math.pi  # rotation about z uniform in [-rotation, rotation] radians
    scale: float = 0.1  # uniform scale in [1 - scale, 1 + scale]
    checkpoint_every: int = 50
    log_every: int = 5
    seed: int = 0
    threads: int = 0  # torch intra-op threads on CPU (0 = torch default)

    def __post_init__(self) -> None:
        checks.check_ranges(self, "train", positive=("steps", "batch_size", "num_points", "checkpoint_every",
                                                     "log_every"),
                            non_negative=("seed", "threads"), positive_float=("lr",),
                            non_negative_float=("weight_decay", "heading_cls_weight", "rotation"))
        checks.above("train", "lr_decay", self.lr_decay, 0.0, 1.0)
        checks.at_least("train", "scale", self.scale, 0.0, integer=False)
        if self.scale >= 1:
            raise ValueError(f"config: [train] scale: expected a number in [0, 1), got {self.scale!r}")
        for d in self.decay_at:
            checks.at_least("train", "decay_at", d, 0)


@dataclass(frozen=True)
class ShapePriorTrainConfig:
    steps: int = 3000
    batch_size: int = 16  # shapes per step (paper: 32)
    lr: float = 1e-4  # paper: Adam 5e-5 at batch 32 over far more steps
    lr_schedule: tuple[tuple[int, float], ...] = ()  # piecewise constant: (from step, lr) pairs override lr
    classes: tuple[str, ...] = CLASSES
    shapes_per_class: int = 48  # training shapes: make_furniture(cls, shape_seed_base + i)
    shape_seed_base: int = 20_000_000  # the rooms draw furniture seeds from [0, 2**31): a clash is ~1e-5
    n_surface: int = 2048  # surface samples per shape and step in the pool (x pool_factor cached)
    encoder_points: int = 0  # encoder input per shape and step, drawn from the surface pool (0 = n_surface)
    n_near: int = 1024  # queries per step: surface + N(0, 0.05^2)
    n_uniform: int = 1024  # queries per step: uniform in [-0.5, 0.5]^3
    pool_factor: int = 4  # cached samples per shape = pool_factor x the per-step counts
    checkpoint_every: int = 200
    log_every: int = 20
    seed: int = 0
    threads: int = 0
    bn_recalibration_batches: int = 64  # after training: batch-norm statistics re-estimated over this many batches

    def __post_init__(self) -> None:
        checks.check_ranges(self, "train", positive=("steps", "batch_size", "shapes_per_class", "n_surface", "n_near",
                                                     "n_uniform", "pool_factor", "checkpoint_every", "log_every"),
                            non_negative=("shape_seed_base", "encoder_points", "seed", "threads",
                                          "bn_recalibration_batches"),
                            positive_float=("lr",))
        if self.encoder_points > self.n_surface * self.pool_factor:
            raise ValueError(f"config: [train] encoder_points: expected <= n_surface x pool_factor = "
                             f"{self.n_surface * self.pool_factor} (the cached surface points), got "
                             f"{self.encoder_points}")
        for pair in self.lr_schedule:
            if not (len(pair) == 2 and checks.is_number(pair[0]) and pair[0] >= 0 and checks.is_number(pair[1])
                    and pair[1] > 0):
                raise ValueError(f"config: [train] lr_schedule: expected [[from_step, lr], ...] with steps >= 0 and "
                                 f"lr > 0, got {self.lr_schedule!r}")


@dataclass(frozen=True)
class WeakTrainConfig:
    steps: int = 1500
    batch_size: int = 16  # detected objects per step
    lr: float = 1e-4
    max_scenes: int = 0  # training scenes the detector runs on (0 = all)
    num_points: int = 0  # detector input points (0 = the detector run's num_points)
    score_threshold: float = 0.5  # objectness above which a detection is used (the paper's 0.5)
    nms_iou: float = VOTENET_NMS_IOU
    max_objects: int = 64  # per scene, by score
    group_radius: float = 1.0  # metres around the box centre
    crop_scale: float = 0.0  # > 0: also keep only points inside the box enlarged by this (0 = the paper's ball)
    object_points: int = 2048  # encoder input per object and step
    cache_points: int = 4096  # grouped points kept per detection (resampled to object_points each step)
    sp_init: str = "random"  # SP encoder: "random" (the paper's new encoder) or "prior" (point branch copied)
    checkpoint_every: int = 200
    log_every: int = 20
    seed: int = 0
    threads: int = 0

    def __post_init__(self) -> None:
        checks.check_ranges(self, "train", positive=("steps", "batch_size", "max_objects", "object_points",
                                                     "cache_points", "checkpoint_every", "log_every"),
                            non_negative=("max_scenes", "num_points", "seed", "threads"),
                            positive_float=("lr", "group_radius"), non_negative_float=("crop_scale",))
        checks.above("train", "nms_iou", self.nms_iou, 0.0, 1.0)
        if not checks.is_number(self.score_threshold):
            raise ValueError(f"config: [train] score_threshold: expected a finite number, got {self.score_threshold!r}")


def load_config(path: str | Path | None, train_cls: type, model_cls: type | None) -> tuple[Any, Any]:
    """Read a TOML file with optional [train] and [model] tables (``model_cls`` None: no [model] allowed); unknown
    tables or keys, values of another type and out-of-range values are a ``ValueError`` naming the key."""
    raw = checks.read_toml(path)
    checks.config_tables(raw, {"train", "model"} if model_cls is not None else {"train"}, path)
    model = None
    if model_cls is not None:
        model = checks.build_config(model_cls, raw.get("model", {}), "model")
        checks.check_model_ranges(model)
    return checks.build_config(train_cls, raw.get("train", {}), "train"), model


# ----------------------------------------------------------------------------------------------------------
# checkpoints


def _load(path: str | Path, arch: str | tuple[str, ...], what: str, label: str) -> dict:
    """The checkpoint dict at ``path`` after checking it exists, reads, and is one of ``arch`` (``what``: the
    trainer that writes it; ``label`` names the argument in the messages)."""
    archs = (arch,) if isinstance(arch, str) else arch
    expected = f"a {what} checkpoint (last.pt of `python -m model_core.train {what}`)"
    ckpt = checks.load_torch(path, label, expected, weights_only=False)
    cfg = ckpt.get("model_config")
    got = cfg.get("arch") if isinstance(cfg, dict) else None
    if got not in archs or not isinstance(ckpt.get("model"), dict):
        raise ValueError(f"{label}: {path} is not a {what} checkpoint (model_config arch {got!r}); expected "
                         f"{expected}")
    return ckpt


def _load_state(model: nn.Module, state: dict, path: str | Path, label: str) -> None:
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        first = str(e).strip().splitlines()[0]
        raise ValueError(f"{label}: {path}: the weights do not match its model_config ({first})") from None


def load_detector(path: str | Path) -> tuple[VoteNet, dict]:
    """(VoteNet in eval mode, checkpoint dict) from a checkpoint written by :func:`train_detector`."""
    ckpt = _load(path, "votenet", "scene-detector", "detector")
    model = VoteNet(VoteNetConfig.from_dict(ckpt["model_config"]))
    _load_state(model, ckpt["model"], path, "detector")
    return model.eval(), ckpt


def _prior_from(state: dict, config: dict, path: str | Path = "checkpoint", label: str = "prior") -> ShapePrior:
    prior = ShapePrior(ShapePriorConfig(**{k: v for k, v in config.items() if k != "arch"}))
    _load_state(prior, state, path, label)
    return prior.eval()


def load_shape_prior(path: str | Path) -> tuple[ShapePrior, dict]:
    """(ShapePrior in eval mode with its class means, checkpoint dict) from :func:`train_shape_prior`."""
    ckpt = _load(path, "shape_prior", "shape-prior", "prior")
    return _prior_from(ckpt["model"], ckpt["model_config"], path), ckpt


def load_weak(path: str | Path) -> tuple[nn.Module, ShapePrior, dict]:
    """(trained encoder, the frozen prior it decodes with, checkpoint dict) from :func:`train_weak`.

    The encoder is a ``ResPointNetEncoder`` (``ckpt["weak"]["variant"] == "pe"``: call ``encoder(points)``) or a
    ``SkipPropagationEncoder`` (``"sp"``: ``encoder(points, proposal_features)``).
    """
    ckpt = _load(path, ("respointnet", "skip_propagation"), "scene-weak", "weak")
    cfg = ckpt["model_config"]
    if not isinstance(ckpt.get("prior"), dict) or not isinstance(ckpt.get("weak"), dict):
        raise ValueError(f"weak: {path} has no prior or weak record; expected a scene-weak checkpoint")
    if cfg.get("arch") == "respointnet":
        encoder: nn.Module = ResPointNetEncoder(cfg["hidden"], cfg["c_dim"])
    else:
        encoder = SkipPropagationEncoder(SkipPropagationConfig(**{k: v for k, v in cfg.items() if k != "arch"}))
    _load_state(encoder, ckpt["model"], path, "weak")
    prior = _prior_from(ckpt["prior"]["model"], ckpt["prior"]["model_config"], path, "weak")
    return encoder.eval(), prior, ckpt


# ----------------------------------------------------------------------------------------------------------
# the shared loop


def _loop(
    name: str,
    model: nn.Module,
    params: list[nn.Parameter],
    cfg: Any,
    out: Path,
    step_fn: Callable[[nn.Module, int, np.random.Generator], dict[str, float]],
    lr_fn: Callable[[int], float],
    model_config: dict,
    extra_state: dict,
    rank: int,
    world: int,
    device: torch.device,
) -> tuple[int, float]:
    """Resume from ``out/last.pt``, run ``step_fn`` until ``cfg.steps``, log and checkpoint; (steps, wall s).

    ``step_fn(net, step, rng)`` computes the loss, calls backward and returns the scalars to log (first one =
    'loss'); the optimiser step, learning rate, logging and checkpoints are done here.
    """
    from tqdm import tqdm

    opt = torch.optim.Adam(params, lr=cfg.lr, weight_decay=getattr(cfg, "weight_decay", 0.0))
    ckpt_path = out / "last.pt"
    step, restored = resume(ckpt_path, model, opt, device, rank, world, cfg.seed)
    if restored is not None:  # the random state the checkpoint left: the run goes on as if never stopped
        rng = restored
    else:
        rng = np.random.default_rng([cfg.seed, rank, step] if step else [cfg.seed, rank])
        torch.manual_seed(cfg.seed + 1000 * rank + step)
    net = nn.parallel.DistributedDataParallel(model) if world > 1 else model
    log_path = out / "train_log.csv"
    wall_before = continue_log(log_path, step, rank)
    # rank 0 alone opens the log; a header is written unless the file already has one (a file left empty by a run
    # stopped before its first row gets one too)
    header_done = log_path.exists() and log_path.stat().st_size > 0
    log_file = log_path.open("a", newline="") if rank == 0 else None
    log = csv.writer(log_file) if log_file is not None else None
    t_last = time.time()
    t_start = t_last - wall_before

    def save(states: list[dict[str, Any]] | None) -> None:
        state = {
            "model": model.state_dict(),
            "optimizer": opt.state_dict(),
            "step": step,
            "rng": states,
            "model_config": model_config,
            "train_config": asdict(cfg),
            **extra_state,
        }
        save_atomic(ckpt_path, state)

    bar = tqdm(total=cfg.steps, initial=step, disable=rank != 0, desc=f"train {name}")
    while step < cfg.steps:
        lr = lr_fn(step)
        for group in opt.param_groups:
            group["lr"] = lr
        opt.zero_grad(set_to_none=True)
        scalars = step_fn(net, step, rng)
        opt.step()
        step += 1
        bar.update(1)
        if log is not None and (step % cfg.log_every == 0 or step == cfg.steps):
            now = time.time()
            if not header_done:
                log.writerow(["step", "lr", *scalars, "sec_per_step", "wall_s"])
                header_done = True
            since = (step - 1) % cfg.log_every + 1
            log.writerow([step, f"{lr:.3g}", *(f"{v:.6f}" for v in scalars.values()),
                          f"{(now - t_last) / since:.3f}", f"{now - t_start:.1f}"])
            log_file.flush()
            bar.set_postfix(loss=f"{scalars['loss']:.4f}")
            t_last = now
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            states = rng_states(rng, device, world)  # every rank's, gathered (a collective)
            if rank == 0:
                save(states)
    bar.close()
    if log_file is not None:
        log_file.close()
    if rank == 0 and not ckpt_path.exists():  # steps reached before any step ran in this call
        save(rng_states(rng, device, 1) if world == 1 else None)
    return step, time.time() - t_start


def _setup(cfg: Any) -> tuple[int, int, torch.device]:
    """(rank, world size, device), with torch seeded from ``cfg.seed`` (the same on every rank): the networks the
    trainers build next start from an initialisation the config fixes, as the completion trainer's do."""
    rank, world, device = dist_setup()
    if cfg.threads and device.type == "cpu":
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    return rank, world, device


def _finish(out: Path, rank: int, world: int, steps: int, wall: float, extra: dict | None = None) -> None:
    if rank == 0:
        (out / "done.json").write_text(json.dumps({"steps": steps, "wall_s": wall, **(extra or {})}))
    if world > 1:
        torch.distributed.destroy_process_group()


# ----------------------------------------------------------------------------------------------------------
# detector


def augment_scene(
    xyz: np.ndarray, boxes: np.ndarray, cfg: DetectorTrainConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """One random flip / z-rotation / scale applied to points ``(N, 3)`` and boxes ``(K, 8)`` alike.

    Flip about the x axis (y -> -y): heading -> -heading; about the y axis (x -> -x): heading -> pi - heading;
    rotation by t about z: centres rotated, heading + t; scale s: centres and sizes times s (uniform, so an
    oriented box stays a box). Rotation and scale are about the origin (the room centre), so the floor stays at
    z = 0 up to the scale. Returns new float32 arrays.
    """
    pts = xyz.astype(np.float64).copy()
    b = boxes.astype(np.float64).copy()
    if cfg.flip and rng.random() < 0.5:
        pts[:, 1] *= -1
        b[:, 1] *= -1
        b[:, 6] = -b[:, 6]
    if cfg.flip and rng.random() < 0.5:
        pts[:, 0] *= -1
        b[:, 0] *= -1
        b[:, 6] = math.pi - b[:, 6]
    t = rng.uniform(-cfg.rotation, cfg.rotation) if cfg.rotation > 0 else 0.0
    c, s = math.cos(t), math.sin(t)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    pts = pts @ rot.T
    b[:, :3] = b[:, :3] @ rot.T
    b[:, 6] = np.mod(b[:, 6] + t + math.pi, 2 * math.pi) - math.pi
    k = rng.uniform(1 - cfg.scale, 1 + cfg.scale) if cfg.scale > 0 else 1.0
    pts *= k
    b[:, :6] *= k
    return pts.astype(np.float32), b.astype(np.float32)


def detector_batch(
    data: SceneShards, cfg: DetectorTrainConfig, model_cfg: VoteNetConfig, rng: np.random.Generator
) -> tuple[torch.Tensor, torch.Tensor, Any]:
    """(points (B, N, 3 + F), fps_idx (B, M1), SceneTargets) for ``cfg.batch_size`` random training scenes."""
    pts, idx, targets = [], [], []
    for i in rng.integers(len(data), size=cfg.batch_size):
        vert, boxes, ins, _ = data[int(i)]
        keep = subsample_indices(len(vert), cfg.num_points, rng)
        xyz, b = augment_scene(vert[keep, :3], boxes, cfg, rng)
        p, f = detector_input(xyz, vert[keep, 3:6] if cfg.use_color else None, model_cfg.sa_points[0])
        pts.append(p)
        idx.append(f)
        targets.append(scene_targets(xyz, ins[keep], b, model_cfg))
    return torch.from_numpy(np.stack(pts)), torch.from_numpy(np.stack(idx)), collate_targets(targets)


def train_detector(
    data_dir: str | Path, out_dir: str | Path, config_path: str | Path | None = None, steps: int | None = None
) -> Path:
    """Train VoteNet on the scenes in ``data_dir`` (train split); checkpoints and train_log.csv go to ``out_dir``."""
    cfg, model_cfg = load_config(config_path, DetectorTrainConfig, VoteNetConfig)
    cfg = cfg if steps is None else replace(cfg, steps=steps)
    expected = 1 + (3 if cfg.use_color else 0)
    if model_cfg.in_features != expected:
        raise ValueError(f"config: [model] in_features must be {expected} with use_color = {cfg.use_color}")
    checks.check_dataset(data_dir, ("train",), "scenes")
    out = Path(out_dir)
    checks.check_resume(out, {"arch": "votenet", **asdict(model_cfg)}, {"arch": "votenet", **asdict(VoteNetConfig())})
    data = SceneShards(data_dir, "train")
    rank, world, device = _setup(cfg)
    out.mkdir(parents=True, exist_ok=True)
    model = VoteNet(model_cfg).to(device)
    s = model_cfg.sa_points[1]
    loss_cfg = VoteNetLossConfig(heading_cls=cfg.heading_cls_weight)

    def step_fn(net: nn.Module, step: int, rng: np.random.Generator) -> dict[str, float]:
        points, fps_idx, targets = detector_batch(data, cfg, model_cfg, rng)
        points, fps_idx = points.to(device), fps_idx.to(device)
        targets = type(targets)(*(t.to(device) for t in targets))
        parts = votenet_loss(net(points, fps_idx), targets, fps_idx[:, :s], model_cfg, loss_cfg)
        parts.total.backward()
        return {"loss": parts.total.item(), **{k: v.item() for k, v in parts._asdict().items() if k != "total"}}

    def lr_fn(step: int) -> float:
        return cfg.lr * cfg.lr_decay ** sum(step >= d for d in cfg.decay_at)

    done, wall = _loop("detector", model, list(model.parameters()), cfg, out, step_fn, lr_fn, model.config_dict(),
                       {"data": data.manifest.get("config", {})}, rank, world, device)
    _finish(out, rank, world, done, wall)
    return out / "last.pt"


# ----------------------------------------------------------------------------------------------------------
# shape prior


def _shape_pool(cls: str, seed: int, cfg: ShapePriorTrainConfig, cache: Path) -> dict[str, np.ndarray]:
    """SDF sample pool of one training shape (cached as npz): surface (P, 3), near (Q, 3)+signs, uniform+signs."""
    from model_core.synth.furniture import make_furniture, sdf_samples

    path = cache / f"{cls}_{seed}_{cfg.n_surface}_{cfg.n_near}_{cfg.n_uniform}_{cfg.pool_factor}.npz"
    if path.exists():
        with np.load(path) as z:
            return dict(z)
    f = cfg.pool_factor
    mesh, _ = make_furniture(cls, seed)
    s = sdf_samples(mesh, cfg.n_surface * f, cfg.n_near * f, cfg.n_uniform * f, seed=seed % (2**31))
    q = cfg.n_near * f
    pool = {
        "surface": s.surface,
        "near": s.points[:q],
        "near_signs": s.signs[:q],
        "uniform": s.points[q:],
        "uniform_signs": s.signs[q:],
    }
    # a temporary name of this call's own: under torchrun every rank builds the same pools at once, and a shared
    # temporary file would be written by two processes and renamed away under the other's feet
    fd, tmp = tempfile.mkstemp(dir=cache, prefix=f".{path.stem}.", suffix=".tmp.npz")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **pool)
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)
    return pool


def prior_batch(
    pools: list[dict[str, np.ndarray]], cfg: ShapePriorTrainConfig, rng: np.random.Generator, shapes: np.ndarray
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(surface (B, encoder_points, 3), queries (B, n_near + n_uniform, 3), signs (B, M)) resampled from the pools."""
    surf, qs, signs = [], [], []
    n_enc = cfg.encoder_points or cfg.n_surface
    for i in shapes:
        p = pools[int(i)]
        surf.append(p["surface"][rng.choice(len(p["surface"]), n_enc, replace=False)])
        a = rng.choice(len(p["near"]), cfg.n_near, replace=False)
        b = rng.choice(len(p["uniform"]), cfg.n_uniform, replace=False)
        qs.append(np.concatenate([p["near"][a], p["uniform"][b]]))
        signs.append(np.concatenate([p["near_signs"][a], p["uniform_signs"][b]]))
    return (torch.from_numpy(np.stack(surf)), torch.from_numpy(np.stack(qs)), torch.from_numpy(np.stack(signs)))


@torch.no_grad()
def encode_pools(
    encoder: nn.Module, pools: list[dict[str, np.ndarray]], n_surface: int, device: torch.device, batch: int = 16
) -> torch.Tensor:
    """(S, C) embeddings of every pool's first ``n_surface`` surface points (the pools are shuffled samples)."""
    out = []
    for s in range(0, len(pools), batch):
        x = torch.from_numpy(np.stack([p["surface"][:n_surface] for p in pools[s : s + batch]])).to(device)
        out.append(encoder(x).cpu())
    return torch.cat(out)


@torch.no_grad()
def recalibrate_batch_norm(model: ShapePrior, batch_fn: Callable[[np.random.Generator], tuple[torch.Tensor, ...]],
                           batches: int, device: torch.device, seed: int = 0) -> None:
    """Re-estimate every batch norm's running mean / variance as a plain average over ``batches`` training batches
    with the final weights (no gradient, no weight change).

    The running statistics kept during training follow the weights with momentum 0.1 and lag behind them; in eval
    mode that lag cost the CBN decoder 4-11 points of held-out sign accuracy against batch statistics (measured
    on this session's runs). ``batches = 0`` leaves the statistics as trained.
    """
    if batches <= 0:
        return
    norms = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    saved = [m.momentum for m in norms]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # cumulative average
    model.train()
    rng = np.random.default_rng([seed, 99])
    for _ in range(batches):
        surface, queries, _ = batch_fn(rng)
        model(surface.to(device), queries.to(device))
    for m, momentum in zip(norms, saved, strict=True):
        m.momentum = momentum
    model.eval()


def train_shape_prior(out_dir: str | Path, config_path: str | Path | None = None, steps: int | None = None) -> Path:
    """Train the shape prior on procedural furniture; sets ``class_means`` and writes ``embeddings.pt``."""
    from tqdm import tqdm

    cfg, model_cfg = load_config(config_path, ShapePriorTrainConfig, ShapePriorConfig)
    cfg = cfg if steps is None else replace(cfg, steps=steps)
    unknown = set(cfg.classes) - set(CLASSES)
    if unknown or not cfg.classes:
        raise ValueError(f"config: [train] classes must be a non-empty subset of {list(CLASSES)}, got {cfg.classes}")
    if model_cfg.num_classes != len(CLASSES):
        raise ValueError(f"config: [model] num_classes must be {len(CLASSES)} (class ids index class_means)")
    out = Path(out_dir)
    checks.check_resume(out, {"arch": "shape_prior", **asdict(model_cfg)},
                        {"arch": "shape_prior", **asdict(ShapePriorConfig())})
    rank, world, device = _setup(cfg)
    cache = out / "sdf_cache"
    cache.mkdir(parents=True, exist_ok=True)
    shapes = [(c, cfg.shape_seed_base + i) for c in cfg.classes for i in range(cfg.shapes_per_class)]
    pools = [_shape_pool(c, s, cfg, cache) for c, s in tqdm(shapes, desc="sdf pools", disable=rank != 0)]
    labels = np.array([CLASSES.index(c) for c, _ in shapes], dtype=np.int64)
    model = ShapePrior(model_cfg).to(device)

    def step_fn(net: nn.Module, step: int, rng: np.random.Generator) -> dict[str, float]:
        pick = rng.integers(len(pools), size=cfg.batch_size)
        surface, queries, signs = (t.to(device) for t in prior_batch(pools, cfg, rng, pick))
        z, pred = net(surface, queries)
        loss = sign_loss(pred, signs)
        loss.backward()
        acc = ((pred < 0) == (signs < 0)).float().mean()
        return {"loss": loss.item(), "sign_acc": acc.item(), "z_norm": z.detach().norm(dim=1).mean().item()}

    def lr_fn(step: int) -> float:
        return next((lr for start, lr in sorted(cfg.lr_schedule, reverse=True) if step >= start), cfg.lr)

    done, wall = _loop("shape prior", model, list(model.parameters()), cfg, out, step_fn, lr_fn,
                       model.config_dict(), {}, rank, world, device)
    if rank == 0:
        recalibrate_batch_norm(model, lambda rng: prior_batch(pools, cfg, rng, rng.integers(len(pools),
                                                                                      size=cfg.batch_size)),
                               cfg.bn_recalibration_batches, device, seed=cfg.seed)
        model.eval()
        emb = encode_pools(model.encoder, pools, cfg.encoder_points or cfg.n_surface, device)  # (S, C)
        lab = torch.from_numpy(labels)
        for k in range(len(CLASSES)):
            if (lab == k).any():
                model.class_means[k] = emb[lab == k].mean(dim=0).to(device)
        ckpt = torch.load(out / "last.pt", map_location="cpu", weights_only=False)
        ckpt["model"] = {k: v.cpu() for k, v in model.state_dict().items()}
        ckpt["shapes"] = [{"cls": c, "seed": s} for c, s in shapes]
        save_atomic(out / "last.pt", ckpt)
        save_atomic(out / "embeddings.pt", {"embeddings": emb, "labels": lab, "shapes": ckpt["shapes"]})
    _finish(out, rank, world, done, wall)
    return out / "last.pt"


# ----------------------------------------------------------------------------------------------------------
# weak supervision


class Detections(NamedTuple):
    """Detections of one scene, by descending objectness: boxes (K, 7) [cx, cy, cz, l, w, h, heading], labels (K,),
    scores (K,) objectness, class_prob (K,) probability of the label, class_probs (K, NC) of every class,
    features (K, C_f) proposal features, points (N, 3) the detector's input (the scene's random subset)."""

    boxes: np.ndarray
    labels: np.ndarray
    scores: np.ndarray
    class_prob: np.ndarray
    class_probs: np.ndarray
    features: np.ndarray
    points: np.ndarray


@torch.no_grad()
def detect_scene(
    detector: VoteNet,
    xyz: np.ndarray,
    rgb: np.ndarray | None,
    num_points: int,
    rng: np.random.Generator,
    score_threshold: float = 0.5,
    nms_iou: float = VOTENET_NMS_IOU,
    max_objects: int = 64,
    device: torch.device | None = None,
) -> Detections:
    """Run the detector on one scene (:class:`Detections`).

    A random subset of ``num_points`` points is fed; per-class NMS at ``nms_iou``; detections with objectness
    > ``score_threshold``, at most ``max_objects`` by descending objectness.
    """
    device = device or torch.device("cpu")
    keep = subsample_indices(len(xyz), num_points, rng)
    pts, idx = detector_input(xyz[keep], None if rgb is None else rgb[keep], detector.cfg.sa_points[0])
    out, feat = detector.forward_with_features(
        torch.from_numpy(pts)[None].to(device), torch.from_numpy(idx)[None].to(device)
    )
    o = {k: v[0].cpu().numpy() for k, v in out._asdict().items()}
    dec = decode_boxes(o["center"], o["heading_scores"], o["heading_residuals"], o["size_scores"],
                       o["size_residuals"], o["sem_scores"], o["objectness"], np.asarray(detector.cfg.mean_sizes))
    f = feat[0].transpose(0, 1).cpu().numpy()  # (P, C_f)
    d = select_detections(dec, f, score_threshold, max_objects, nms_iou, score="objectness", per_class_nms=True)
    return Detections(d["boxes"], d["labels"], d["scores"], d["class_prob"], d["class_probs"], d["features"],
                      xyz[keep])


def _detections(
    detector: VoteNet, data: SceneShards, cfg: WeakTrainConfig, num_points: int, use_color: bool, rank: int
) -> dict[str, np.ndarray]:
    """Detections over the training scenes with their grouped, aligned points (the weak supervision's data)."""
    from tqdm import tqdm

    n = len(data) if cfg.max_scenes <= 0 else min(cfg.max_scenes, len(data))
    rng = np.random.default_rng([cfg.seed, 7])
    pts, labels, feats, boxes, scores, scene = [], [], [], [], [], []
    for i in tqdm(range(n), desc="detect", disable=rank != 0):
        vert = data[i][0]
        xyz, rgb = vert[:, :3], (vert[:, 3:6] if use_color else None)
        det = detect_scene(detector, xyz, rgb, num_points, rng, cfg.score_threshold, cfg.nms_iou, cfg.max_objects)
        b, lab, sc, f = det.boxes, det.labels, det.scores, det.features
        for k in range(len(b)):
            pts.append(group_object_points(xyz, b[k], cfg.cache_points, cfg.group_radius, rng,
                                           cfg.crop_scale if cfg.crop_scale > 0 else None))
        labels += lab.tolist()
        feats += list(f)
        boxes += list(b)
        scores += sc.tolist()
        scene += [i] * len(b)
    if not pts:
        raise ValueError(
            f"detector: no detection above score_threshold = {cfg.score_threshold} in {n} training scenes"
        )
    return {
        "points": np.stack(pts).astype(np.float32),  # (D, cache_points, 3) unit box frame
        "labels": np.asarray(labels, dtype=np.int64),
        "features": np.stack(feats).astype(np.float32),  # (D, C_f)
        "boxes": np.stack(boxes).astype(np.float32),  # (D, 7)
        "scores": np.asarray(scores, dtype=np.float32),
        "scene": np.asarray(scene, dtype=np.int64),
    }


def _detection_settings(cfg: WeakTrainConfig, num_points: int, detector_ckpt: str | Path,
                        data_dir: str | Path) -> dict[str, Any]:
    """What the cached detections depend on: the detector, the scenes and the config keys ``_detections`` reads."""
    keys = ("max_scenes", "score_threshold", "nms_iou", "max_objects", "group_radius", "crop_scale", "cache_points",
            "seed")
    return {"detector_ckpt": str(Path(detector_ckpt).resolve()), "data": str(Path(data_dir).resolve()),
            "num_points": int(num_points), **{k: getattr(cfg, k) for k in keys}}


def _check_detection_cache(cache: Path, stored: np.ndarray | None, made_with: dict[str, Any]) -> None:
    """ValueError when ``cache`` was made with other settings than this run's (it would be reused silently). A
    cache from before the settings were recorded (no ``settings`` array) is used as it is."""
    if stored is None:
        return
    was = json.loads(str(stored))
    differ = [k for k in sorted(set(was) | set(made_with)) if was.get(k) != made_with.get(k)]
    if differ:
        said = ", ".join(f"{k} = {was.get(k)!r} there, {made_with.get(k)!r} here" for k in differ[:4])
        raise ValueError(f"out: {cache} holds detections made with other settings ({said}); expected the same "
                         "detector, data and config to reuse them, or a new folder (or delete that file)")


def train_weak(
    variant: str,
    target: str,
    detector_ckpt: str | Path,
    prior_ckpt: str | Path,
    data_dir: str | Path,
    out_dir: str | Path,
    config_path: str | Path | None = None,
    steps: int | None = None,
) -> Path:
    """Weakly supervised encoder (``variant`` "pe" | "sp", ``target`` "mean" | "random"); see the module docstring.

    The detections are computed once (the detector is frozen) and cached in ``out_dir/detections.npz``.
    A run reuses that cache only with the detector, data and detection settings that made it (ValueError otherwise).
    ``target="random"`` reads ``embeddings.pt`` next to ``prior_ckpt`` (written by :func:`train_shape_prior`).
    """
    if variant not in ("pe", "sp"):
        raise ValueError(f"variant: expected 'pe' or 'sp', got {variant!r}")
    if target not in ("mean", "random"):
        raise ValueError(f"target: expected 'mean' or 'random', got {target!r}")
    cfg, _ = load_config(config_path, WeakTrainConfig, None)
    cfg = cfg if steps is None else replace(cfg, steps=steps)
    if cfg.sp_init not in ("random", "prior"):
        raise ValueError(f"config: [train] sp_init must be 'random' or 'prior', got {cfg.sp_init!r}")
    detector, det_ckpt = load_detector(detector_ckpt)
    prior, _ = load_shape_prior(prior_ckpt)
    out = Path(out_dir)
    pcfg = prior.cfg
    if variant == "pe":
        expected = {"arch": "respointnet", "hidden": pcfg.encoder_hidden, "c_dim": pcfg.c_dim}
    else:  # the proposal features are the detector's aggregation output
        expected = {"arch": "skip_propagation",
                    **asdict(SkipPropagationConfig(detector.cfg.agg_mlp[-1], pcfg.encoder_hidden, pcfg.c_dim))}
    previous = checks.check_resume(out, expected, extra={"weak": {"variant": variant, "target": target}})
    if previous is not None:
        for key, given in (("detector_ckpt", detector_ckpt), ("prior_ckpt", prior_ckpt)):
            was = previous["weak"].get(key)
            if was and Path(was).resolve() != Path(given).resolve():
                raise ValueError(f"out: {out} was trained with {key.split('_')[0]} {was}, not {given}; expected the "
                                 "same checkpoints to resume it, or a new folder")
    if not (out / "detections.npz").exists():
        checks.check_dataset(data_dir, ("train",), "scenes")
    if target == "random" and not (Path(prior_ckpt).parent / "embeddings.pt").exists():
        raise ValueError(f"prior_ckpt: target='random' needs {Path(prior_ckpt).parent / 'embeddings.pt'} "
                         "(written by train_shape_prior)")
    rank, world, device = _setup(cfg)
    out.mkdir(parents=True, exist_ok=True)
    for p in prior.parameters():
        p.requires_grad_(False)  # the decoder (and the prior's own encoder) stay frozen
    det_train = det_ckpt.get("train_config", {})
    num_points = cfg.num_points or int(det_train.get("num_points", 16384))
    use_color = bool(det_train.get("use_color", False))

    cache = out / "detections.npz"
    made_with = _detection_settings(cfg, num_points, detector_ckpt, data_dir)
    if cache.exists():
        with np.load(cache) as z:
            dets = dict(z)
        _check_detection_cache(cache, dets.pop("settings", None), made_with)
    else:
        dets = _detections(detector, SceneShards(data_dir, "train"), cfg, num_points, use_color, rank)
        if rank == 0:
            np.savez(out / "detections.tmp.npz", **dets, settings=np.array(json.dumps(made_with)))
            os.replace(out / "detections.tmp.npz", cache)
    del detector

    if variant == "pe":
        encoder: nn.Module = copy.deepcopy(prior.encoder)
        for p in encoder.parameters():
            p.requires_grad_(True)
        enc_config = {"arch": "respointnet", "hidden": pcfg.encoder_hidden, "c_dim": pcfg.c_dim}
    else:
        sp = SkipPropagationEncoder(SkipPropagationConfig(dets["features"].shape[1], pcfg.encoder_hidden, pcfg.c_dim))
        if cfg.sp_init == "prior":
            sp.load_point_branch(prior.encoder)
        encoder, enc_config = sp, sp.config_dict()
    encoder = encoder.to(device).train()

    means = prior.class_means.detach().to(device)  # (NC, C)
    by_class: dict[int, torch.Tensor] = {}
    if target == "random":
        emb_path = Path(prior_ckpt).parent / "embeddings.pt"  # its existence was checked before any work
        emb = torch.load(emb_path, map_location="cpu", weights_only=False)
        by_class = {k: emb["embeddings"][emb["labels"] == k].to(device) for k in range(len(CLASSES))}
    labels = dets["labels"]
    known = np.array([target == "mean" or len(by_class.get(int(k), ())) > 0 for k in labels])
    usable = np.flatnonzero(known)
    if len(usable) == 0:
        raise ValueError("detections: none of the detected classes has training embeddings in the prior")

    def step_fn(net: nn.Module, step: int, rng: np.random.Generator) -> dict[str, float]:
        pick = usable[rng.integers(len(usable), size=cfg.batch_size)]
        cached = dets["points"].shape[1]
        sel = np.stack([rng.choice(cached, cfg.object_points, replace=cached < cfg.object_points) for _ in pick])
        pts = torch.from_numpy(dets["points"][pick[:, None], sel]).to(device)  # (B, N, 3)
        lab = labels[pick]
        if target == "mean":
            z_t = means[torch.from_numpy(lab).to(device)]  # (B, C)
        else:
            z_t = torch.stack([by_class[int(k)][int(rng.integers(len(by_class[int(k)])))] for k in lab])
        z = net(pts) if variant == "pe" else net(pts, torch.from_numpy(dets["features"][pick]).to(device))
        loss = retrieval_loss(z, z_t)
        loss.backward()
        return {"loss": loss.item(), "z_norm": z.detach().norm(dim=1).mean().item()}

    extra = {
        "prior": {"model": {k: v.cpu() for k, v in prior.state_dict().items()}, "model_config": prior.config_dict()},
        "weak": {"variant": variant, "target": target, "detector_ckpt": str(detector_ckpt),
                 "prior_ckpt": str(prior_ckpt), "num_points": num_points, "detections": int(len(labels))},
    }
    done, wall = _loop(f"weak {variant}/{target}", encoder, list(encoder.parameters()), cfg, out, step_fn,
                       lambda s: cfg.lr, enc_config, extra, rank, world, device)
    _finish(out, rank, world, done, wall, {"detections": int(len(labels))})
    return out / "last.pt"
