"""Training loop for the completion networks (S2U-Net, PCN): CPU by default, CUDA when present, DDP via torchrun.

Loss (paper eq. 3): EMD(coarse, subsampled GT) + gamma * CD-L1(fine, GT), gamma ramped like PCN's alpha.
Optionally (`repulsion` > 0, S2U-Net's stage 2 in docs/completion.md) + PU-Net's repulsion on the expanded points.
To fit a CPU budget the fine stage is run on a random subset of coarse points each step (both networks expand
every coarse point independently of the others) and compared with the region of the ground truth those coarse
points stand for (`expanded_region`); the coarse EMD uses a random subset of the 16384 GT points (`TrainConfig`).
The subset is either one random set for the batch or, per sample, a ball of neighbouring coarse points
(`ball_subset`); with `fine_fps` the Chamfer term scores only the expanded points the pipeline's final farthest
point sampling would keep (`fps_kept`; docs/completion_experiments.md, stage 11).
Checkpoints hold the model config, the weights, the optimiser, the step and every rank's random state, and are
resumed automatically: a resumed run continues exactly as an uninterrupted one.

Shapes: B batch, N input points, P coarse points, M fine points, G ground-truth points.
"""

from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from model_core.data.cars import CarShards
from model_core.losses.chamfer import chamfer_halves
from model_core.losses.emd import emd_subset
from model_core.losses.repulsion import repulsion
from model_core.nets.pcn import PCN, PCNConfig
from model_core.nets.s2unet import S2UNet, S2UNetConfig
from model_core.nets.s2unet_branches import widen_state
from model_core.pipelines.completion import OUTPUT_POINTS
from model_core.train import checks
from model_core.train.run import continue_log, dist_setup, resume, rng_states, save_atomic


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 3000
    batch_size: int = 8
    lr: float = 1e-4 * 3  # the paper's 1e-4 x 3: a short schedule, see docs/completion.md
    lr_decay: float = 0.7  # x0.7 every `decay_every` steps, floor `lr_min` (paper schedule, scaled)
    decay_every: int = 600
    lr_min: float = 1e-6
    input_points: int = 256  # inputs resampled to this many points while training (any N at inference)
    gt_points: int = 2048  # GT points in each loss term: a random subset (EMD), the expanded region's points (CD)
    coarse_subset: int = 128  # coarse points expanded per step
    coarse_region: str = "random"  # which: "random" (one random set for the batch) or "ball" (`ball_subset`)
    fine_fps: bool = False  # Chamfer on the expanded points the pipeline's final FPS keeps (S2U-Net; stage 11)
    emd_subset: int = 512  # points per cloud in the training EMD
    gamma_ramp: tuple[tuple[int, float], ...] = (
        (0, 0.1),
        (300, 0.5),
        (800, 1.0),
    )  # (step, gamma) as PCN's alpha
    box_jitter: tuple[float, float, float] = (
        0.03,
        0.02,
        0.03,
    )  # yaw (rad), centre (canonical units), log-scale
    repulsion: float = 0.0  # weight of PU-Net's repulsion loss on the expanded points (0 = off, the paper's loss)
    repulsion_h: float = 0.014  # its length scale: sqrt(2) x the wanted spacing (~0.01 for 18k points on a car)
    repulsion_k: int = 4  # neighbours per point
    fine_emd: float = 0.0  # weight of an EMD term between the expanded points and their GT region (0 = off, the
    # paper's loss; PU-GAN's reconstruction loss for its dense output; docs/completion_experiments.md, stage 15)
    completeness: float = 1.0  # weight of the fine Chamfer term's GT -> output half against its output -> GT half
    # (1 = plain CD-L1, the paper's loss; the term is (accuracy + w completeness) / (1 + w); stage 18)
    init_from: str = ""  # warm start: a checkpoint whose matching weights start a new run (see warm_start)
    checkpoint_every: int = 200
    log_every: int = 10
    seed: int = 0  # data order and init; a warm start (init_from) with its source's seed replays its source's batches
    threads: int = 0  # torch intra-op threads on CPU (0 = torch default)

    def __post_init__(self) -> None:
        if self.coarse_region not in ("random", "ball"):
            raise ValueError(f"coarse_region: expected 'random' or 'ball', got {self.coarse_region!r}")
        checks.check_ranges(
            self, "train",
            positive=("steps", "batch_size", "decay_every", "input_points", "gt_points", "coarse_subset",
                      "emd_subset", "repulsion_k", "checkpoint_every", "log_every"),
            non_negative=("seed", "threads"), positive_float=("lr", "repulsion_h", "completeness"),
            non_negative_float=("lr_min", "repulsion", "fine_emd"))
        checks.above("train", "lr_decay", self.lr_decay, 0.0, 1.0)
        ramp = self.gamma_ramp
        if not ramp or not all(isinstance(p, tuple) and len(p) == 2 and checks.is_number(p[0]) and p[0] >= 0
                               and checks.is_number(p[1]) and p[1] >= 0 for p in ramp):
            raise ValueError(f"config: [train] gamma_ramp: expected [[step, gamma], ...] with steps and gammas >= 0, "
                             f"got {ramp!r}")
        # gamma_at takes the last entry whose step is reached: an unordered ramp would be read as another one
        if any(a[0] >= b[0] for a, b in zip(ramp[:-1], ramp[1:], strict=True)):
            raise ValueError(f"config: [train] gamma_ramp: expected steps in increasing order, got {ramp!r}")
        if self.lr_min > self.lr:  # a floor above the starting rate would raise the rate, not bound its decay
            raise ValueError(f"config: [train] lr_min: expected a number <= lr = {self.lr:g}, got {self.lr_min!r}")
        if not (len(self.box_jitter) == 3 and all(checks.is_number(x) and x >= 0 for x in self.box_jitter)):
            raise ValueError(f"config: [train] box_jitter: expected 3 numbers >= 0 (yaw, centre, log-scale), "
                             f"got {self.box_jitter!r}")


def load_config(path: str | Path | None, model: str) -> tuple[TrainConfig, S2UNetConfig | PCNConfig]:
    """Read a TOML file with optional [train] and [model] tables; unknown tables or keys, values of another type
    and out-of-range values are a ``ValueError`` naming the key."""
    if model not in ("s2unet", "pcn"):
        raise ValueError(f"model: expected 's2unet' or 'pcn', got {model!r}")
    raw = checks.read_toml(path)
    checks.config_tables(raw, {"train", "model"}, path)
    model_cls = S2UNetConfig if model == "s2unet" else PCNConfig
    train_cfg = checks.build_config(TrainConfig, raw.get("train", {}), "train")
    model_cfg = checks.build_config(model_cls, raw.get("model", {}), "model")
    checks.check_model_ranges(model_cfg)
    if model == "s2unet" and model_cfg.knn > model_cfg.num_coarse:
        raise ValueError(f"config: [model] knn: expected <= num_coarse = {model_cfg.num_coarse}, got {model_cfg.knn}")
    if model == "s2unet" and model_cfg.neighbours >= model_cfg.num_coarse:
        raise ValueError(f"config: [model] neighbours: expected < num_coarse = {model_cfg.num_coarse} (other coarse "
                         f"points), got {model_cfg.neighbours}")
    if train_cfg.coarse_subset > model_cfg.num_coarse:
        raise ValueError(f"config: [train] coarse_subset: expected <= [model] num_coarse = {model_cfg.num_coarse}, "
                         f"got {train_cfg.coarse_subset}")
    return train_cfg, model_cfg


def build_model(arch: str, cfg: dict | S2UNetConfig | PCNConfig | None = None) -> nn.Module:
    """Rebuild a network from its name and config (a dataclass or the dict stored in a checkpoint)."""
    if arch not in ("s2unet", "pcn"):
        raise ValueError(f"arch: expected 's2unet' or 'pcn', got {arch!r}")
    cls, cfg_cls = (S2UNet, S2UNetConfig) if arch == "s2unet" else (PCN, PCNConfig)
    if isinstance(cfg, dict):
        table = {k: v for k, v in cfg.items() if k != "arch"}
        bad = set(table) - {f.name for f in fields(cfg_cls)}
        if bad:
            raise ValueError(f"model_config: unknown keys {sorted(bad)} for {arch}; expected some of "
                             f"{sorted(f.name for f in fields(cfg_cls))}")
        cfg = cfg_cls(**table)
    return cls(cfg or cfg_cls())


CHECKPOINT = "a checkpoint written by `python -m model_core.train completion` (runs/<name>/last.pt)"


def _model_defaults(arch: str) -> dict:
    """The config dict of a default network of `arch` (what a key missing from an older checkpoint stands for)."""
    return {"arch": arch, **asdict(S2UNetConfig() if arch == "s2unet" else PCNConfig())}


def load_checkpoint(path: str | Path) -> tuple[nn.Module, dict]:
    """(model in eval mode, checkpoint dict) from a checkpoint written by `train`; a missing or unreadable file,
    another kind of checkpoint, or weights that do not fit the checkpoint's own model config are a ValueError."""
    ckpt = checks.load_torch(path, "checkpoint", CHECKPOINT)
    cfg = ckpt.get("model_config")
    if not isinstance(cfg, dict) or not isinstance(ckpt.get("model"), dict):
        raise ValueError(f"checkpoint: {path} has no model weights and model_config; expected {CHECKPOINT}")
    if cfg.get("arch") not in ("s2unet", "pcn"):
        raise ValueError(f"checkpoint: {path} is a {cfg.get('arch')!r} checkpoint; expected an s2unet or pcn one")
    try:
        model = build_model(cfg["arch"], cfg)
    except (TypeError, ValueError) as e:
        raise ValueError(f"checkpoint: {path}: its model_config does not build a network: {e}") from None
    own = model.state_dict()
    state = ckpt["model"]
    missing, unexpected = sorted(set(own) - set(state)), sorted(set(state) - set(own))
    resized = sorted(k for k in set(own) & set(state) if tuple(own[k].shape) != tuple(state[k].shape))
    if missing or unexpected or resized:
        raise ValueError(f"checkpoint: {path}: the weights do not match its own model_config (missing "
                         f"{missing[:3]}, unexpected {unexpected[:3]}, other shape {resized[:3]}); expected "
                         "the weights and config that `train` saved together")
    model.load_state_dict(state)
    return model.eval(), ckpt


def gamma_at(step: int, ramp: tuple[tuple[int, float], ...]) -> float:
    gamma = ramp[0][1]
    for s, g in ramp:
        if step >= s:
            gamma = g
    return gamma


def lr_at(step: int, cfg: TrainConfig) -> float:
    return max(cfg.lr * cfg.lr_decay ** (step // cfg.decay_every), cfg.lr_min)


def jitter_pair(inp: np.ndarray, gt: np.ndarray, cfg: TrainConfig, rng: np.random.Generator):
    """Apply one small similarity transform (a box error) to input and ground truth alike (canonical frame, y up).

    Real boxes are off by centimetres and about a degree (REFERENCES.md §1); training on consistently perturbed
    frames teaches the network to follow the observed points rather than the box.
    """
    yaw = rng.normal(scale=cfg.box_jitter[0])
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array(
        [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype=np.float32
    )  # about the canonical up axis
    shift = rng.normal(scale=cfg.box_jitter[1], size=3).astype(np.float32)
    scale = np.float32(math.exp(rng.normal(scale=cfg.box_jitter[2])))
    return (inp @ rot.T) * scale + shift, (gt @ rot.T) * scale + shift


def make_batch(data: CarShards, cfg: TrainConfig, rng: np.random.Generator):
    """(inputs (B, N, 3), full ground truth (B, 16384, 3)) as float32 tensors, jittered alike."""
    inputs, gts = [], []
    for _ in range(cfg.batch_size):
        partial, gt = data.sample(rng)
        if len(partial) > cfg.input_points:
            partial = partial[rng.choice(len(partial), cfg.input_points, replace=False)]
        else:  # duplicates change nothing for a max-pooled encoder; this only packs the batch
            partial = partial[rng.choice(len(partial), cfg.input_points, replace=True)]
        partial, gt = jitter_pair(partial, gt, cfg, rng)
        inputs.append(partial)
        gts.append(gt)
    return torch.from_numpy(np.stack(inputs)), torch.from_numpy(np.stack(gts))


def ball_subset(coarse: torch.Tensor, k: int, rng: np.random.Generator) -> torch.Tensor:
    """(B, k) indices: per sample, the k coarse points nearest one randomly chosen coarse point (`coarse_region =
    "ball"`), so that neighbouring patches and their overlaps are trained together, as the final FPS sees them."""
    b, p = coarse.shape[:2]
    if not 1 <= k <= p:
        raise ValueError(f"k: expected 1..{p} coarse points, got {k}")
    with torch.no_grad():
        centre = coarse[torch.arange(b), torch.from_numpy(rng.integers(0, p, b)).to(coarse.device)]  # (B, 3)
        return torch.cdist(centre[:, None], coarse)[:, 0].topk(k, dim=1, largest=False).indices  # (B, k)


def fps_kept(fine: torch.Tensor, keep: float) -> torch.Tensor:
    """The share `keep` of each sample's expanded points that farthest point sampling keeps: (B, round(keep * M), 3),
    the gradient flowing to the kept points (the indices are chosen without it, as in the pipeline)."""
    from model_core.geometry.sampling import farthest_point_sampling_bucket

    m = round(keep * fine.shape[1])
    if m >= fine.shape[1]:
        return fine
    idx = np.stack([farthest_point_sampling_bucket(f, m) for f in fine.detach().cpu().numpy().astype(np.float64)])
    return torch.gather(fine, 1, torch.from_numpy(idx.astype(np.int64)).to(fine.device)[..., None].expand(-1, -1, 3))


def expanded_region(gt: torch.Tensor, coarse: torch.Tensor, subset: torch.Tensor, m: int,
                    rng: np.random.Generator) -> torch.Tensor:
    """The ground-truth points that the expanded coarse points stand for: (B, m, 3).

    When only a subset of coarse points is expanded, the fine Chamfer term must compare them with the part of the
    surface they cover, not with the whole car (which would pull every point's copies towards far-away gaps).
    A GT point belongs to the region when its nearest coarse point is in `subset`; the region is resampled to m
    points (with replacement when smaller). `subset` (P',) is shared by the batch, (B, P') is one set per sample.
    """
    from scipy.spatial import cKDTree

    b, p = coarse.shape[:2]
    rows = subset.cpu().numpy()
    keep = np.zeros((b, p), dtype=bool)  # keep[i, j]: coarse point j of sample i is expanded
    if rows.ndim == 1:
        keep[:, rows] = True
    else:
        keep[np.arange(b)[:, None], rows] = True
    out = []
    for g, c, kept in zip(gt.cpu().numpy(), coarse.detach().cpu().numpy(), keep, strict=True):
        owner = cKDTree(c).query(g)[1]  # (G,)
        region = g[kept[owner]]
        if len(region) == 0:  # degenerate coarse cloud early in training: fall back to the whole car
            region = g
        out.append(region[rng.choice(len(region), m, replace=len(region) < m)])
    return torch.from_numpy(np.stack(out)).to(gt.device)


def warm_start(path: str | Path, model: nn.Module) -> list[str]:
    """Copy every weight of checkpoint `path` into `model` (a grown copy of the same network); the new names.

    `path` is a training checkpoint, or an exported `.onnx` file of the same network (a shipped model: its weights
    come back by name, model_core.nets.onnx_weights), whose tensors are those of the model it was exported from.
    Every tensor of the checkpoint must exist in `model` with the same shape: a warm start may add layers (which keep
    their own initialisation), never drop or resize one, except that an S2U-Net checkpoint may be widened to the
    model's larger expansion width (`S2UNetConfig.channels`; `widen_state`, which keeps what the network computes).
    The optimiser and the step start afresh.
    """
    arch = "s2unet" if isinstance(model, S2UNet) else "pcn"
    if str(path).endswith(".onnx"):
        if not Path(path).is_file():
            raise ValueError(f"init_from: no such file {path}; expected a training checkpoint or a shipped .onnx")
        state, cfg = _onnx_state(path, arch)
        width = cfg.get("channels")
    else:
        ckpt = checks.load_torch(path, "init_from", f"{CHECKPOINT} or a shipped .onnx model")
        if not isinstance(ckpt.get("model"), dict):
            raise ValueError(f"init_from: {path} has no model weights; expected {CHECKPOINT}")
        cfg = ckpt.get("model_config") or {}
        if cfg.get("arch", arch) != arch:
            raise ValueError(f"init_from: {path} is a {cfg.get('arch')!r} checkpoint; expected a {arch!r} one")
        state, width = ckpt["model"], cfg.get("channels")
    own = model.state_dict()
    if isinstance(model, S2UNet) and width and width < model.cfg.channels:  # a wider expansion (widen_state)
        state = widen_state(state, own, width, model.cfg.channels, model.cfg.up_ratio)
    bad = [k for k, v in state.items() if k not in own or own[k].shape != v.shape]
    if bad:
        raise ValueError(f"init_from: {path} does not fit the model: {bad[:5]} missing or of another shape")
    model.load_state_dict(state, strict=False)
    return sorted(set(own) - set(state))


def _onnx_state(path: str | Path, arch: str | None = None) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The state dict of a shipped model and its network config: the network is rebuilt from the entry of the
    `manifest.json` beside it (arch and config) and filled from the file's initializers. With ``arch``, a model of
    another network is a ``ValueError``."""
    from model_core.nets.onnx_weights import state_dict_from_onnx

    path = Path(path)
    manifest = path.parent / "manifest.json"
    raw = checks.read_json(manifest, "init_from") if manifest.exists() else {"models": {}}
    entries = raw.get("models") if isinstance(raw, dict) else None
    if not isinstance(entries, dict):
        raise ValueError(f"init_from: {manifest} is not a manifest (expected a JSON object whose \"models\" is an "
                         "object of entries)")
    entry = next((e for e in entries.values() if isinstance(e, dict) and e.get("file") == path.name and "arch" in e),
                 None)
    if entry is None:
        raise ValueError(f"init_from: {path} has no entry with an arch in {manifest}; expected a shipped model")
    if arch is not None and entry["arch"] != arch:
        raise ValueError(f"init_from: {path} is a {entry['arch']!r} model; expected a {arch!r} one")
    template = build_model(entry["arch"], entry["config"]).state_dict()
    state = {k: torch.from_numpy(np.array(v)) for k, v in state_dict_from_onnx(path, template).items()}
    return state, dict(entry["config"])


def _check_run(arch: str, data_dir: str | Path, out: Path, cfg: TrainConfig,
               model_cfg: S2UNetConfig | PCNConfig) -> dict | None:
    """Everything that can be checked before the (long) data loading and training: the dataset's manifest, the
    run folder that would be resumed (same network, same [model] config, same data). -> the checkpoint being
    resumed (its metadata), or None for a new run."""
    manifest = checks.check_dataset(data_dir, ("train",), "cars")
    if cfg.gt_points > int(manifest.get("gt_points", 16384)):
        raise ValueError(f"config: [train] gt_points: expected <= {manifest.get('gt_points', 16384)} (the dataset's "
                         f"ground-truth points), got {cfg.gt_points}")
    previous = checks.check_resume(out, {"arch": arch, **asdict(model_cfg)}, _model_defaults(arch))
    if previous is not None:
        was = (previous.get("data") or {}).get("version")
        if was and manifest.get("version") and was != manifest["version"]:
            raise ValueError(f"out: {out} was trained on {was!r}; --data {data_dir} is {manifest['version']!r}; "
                             "expected the same dataset to resume, or a new folder (init_from to warm-start)")
    return previous


def step_losses(net: nn.Module, model: S2UNet | PCN, inputs: torch.Tensor, gt: torch.Tensor, cfg: TrainConfig,
                gamma: float, fps_keep: float, rng: np.random.Generator) -> dict[str, torch.Tensor]:
    """One training step's loss and its terms, {loss, emd_coarse, cd_fine, repulsion, emd_fine}: the expanded coarse
    points (a random set or a ball, `coarse_subset` of them), EMD(coarse, GT subset) + gamma * CD-L1(fine, the GT
    region they stand for; its completeness half weighted by `completeness`) (+ repulsion) (+ EMD(fine, that
    region)). ``net`` is ``model`` or its DDP wrapper."""
    if cfg.coarse_region == "ball":  # placed on this step's coarse cloud (one more encoder pass, no gradient)
        with torch.no_grad():
            subset = ball_subset(model.coarse(model.encoder(inputs)), cfg.coarse_subset, rng)
    else:  # one random set for the whole batch
        subset = torch.randperm(model.cfg.num_coarse, device=inputs.device)[: cfg.coarse_subset]
    coarse, fine = net(inputs, subset)
    gt_sub = gt[:, torch.from_numpy(rng.choice(gt.shape[1], cfg.gt_points, replace=False)).to(inputs.device)]
    emd = emd_subset(coarse, gt_sub, cfg.emd_subset).mean()
    scored = fps_kept(fine, fps_keep) if cfg.fine_fps else fine
    region = expanded_region(gt, coarse, subset, cfg.gt_points, rng)
    accuracy, completeness = (h.mean() for h in chamfer_halves(scored, region))  # output -> GT, GT -> output
    cd = (accuracy + completeness) / 2  # CD-L1, logged as cd_fine whatever the weight
    loss = emd + gamma * (accuracy + cfg.completeness * completeness) / (1 + cfg.completeness)
    rep = torch.zeros((), device=inputs.device)
    if cfg.repulsion:
        rep = repulsion(fine, cfg.repulsion_h, cfg.repulsion_k).mean()
        loss = loss + cfg.repulsion * rep
    emd_fine = torch.zeros((), device=inputs.device)
    if cfg.fine_emd:
        emd_fine = emd_subset(scored, region, cfg.emd_subset).mean()
        loss = loss + cfg.fine_emd * emd_fine
    return {"loss": loss, "emd_coarse": emd, "cd_fine": cd, "repulsion": rep, "emd_fine": emd_fine}


LOG_COLUMNS = ["step", "lr", "gamma", "loss", "emd_coarse", "cd_fine", "sec_per_step", "wall_s", "repulsion",
               "emd_fine"]


def _open_log(path: Path, write_header: bool) -> tuple[Any, Any, list[str]]:
    """(file, csv writer, columns) of the run's train_log.csv, appended to; a log from before a column was added
    (repulsion, emd_fine) keeps its columns."""
    columns = LOG_COLUMNS
    if path.exists() and path.stat().st_size:
        columns = path.read_text().splitlines()[0].split(",")
        write_header = False
    f = path.open("a", newline="")
    writer = csv.writer(f)
    if write_header:
        writer.writerow(columns)
    return f, writer, columns


def _save_checkpoint(path: Path, model: nn.Module, opt: torch.optim.Optimizer, step: int, cfg: TrainConfig,
                     data_manifest: dict, rng: list[dict[str, Any]] | None = None) -> None:
    save_atomic(path, {
        "model": model.state_dict(),
        "optimizer": opt.state_dict(),
        "step": step,
        "rng": rng,
        "model_config": model.config_dict(),
        "train_config": asdict(cfg),
        "data": data_manifest,
    })


def train(
    arch: str,
    data_dir: str | Path,
    out_dir: str | Path,
    config_path: str | Path | None = None,
    steps: int | None = None,
) -> Path:
    """Train `arch` on the car shards in `data_dir`; checkpoints and train_log.csv go to `out_dir`."""
    from tqdm import tqdm

    cfg, model_cfg = load_config(config_path, arch)
    if steps is not None:
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise ValueError(f"steps: expected an integer >= 1, got {steps!r}")
        cfg = replace(cfg, steps=steps)
    out = Path(out_dir)
    previous = _check_run(arch, data_dir, out, cfg, model_cfg)
    rank, world, device = dist_setup()
    if cfg.threads and device.type == "cpu":
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed + rank)
    rng = np.random.default_rng(cfg.seed + 1000 * rank)

    model = build_model(arch, model_cfg).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    ckpt_path = out / "last.pt"
    if previous is None and cfg.init_from:
        added = warm_start(cfg.init_from, model)
        if rank == 0:
            print(f"warm start from {cfg.init_from}; new tensors: {added or 'none'}")
    elif previous is not None and rank == 0:
        changed = checks.config_differences(previous.get("train_config") or {}, asdict(cfg))
        print(f"resuming {ckpt_path} at step {previous['step']}"
              + (f"; [train] changed: {'; '.join(changed)}" if changed else ""))
    data = CarShards(data_dir, split="train")
    if rank == 0:  # a data folder made for evaluation (a handful of training cars) is easy to train on by mistake
        print(f"training on {len(data.car_seed)} cars of {data_dir}")
    out.mkdir(parents=True, exist_ok=True)
    step, restored = resume(ckpt_path, model, opt, device, rank, world, cfg.seed)
    if restored is not None:  # the random state the checkpoint left: the run goes on as if never stopped
        rng = restored
    elif step:  # a checkpoint without it (older, another number of processes, or a new seed)
        rng = np.random.default_rng([cfg.seed, rank, step])
        torch.manual_seed(cfg.seed + rank + step)
    net = nn.parallel.DistributedDataParallel(model) if world > 1 else model

    wall_before = continue_log(out / "train_log.csv", step, rank)
    log_file, log, columns = _open_log(out / "train_log.csv", write_header=rank == 0)
    # the share of the dense cloud the pipeline's final FPS keeps (1 for PCN: exactly OUTPUT_POINTS already)
    fps_keep = min(1.0, OUTPUT_POINTS / (model.cfg.num_dense if arch == "s2unet" else model.cfg.num_fine))
    t_last = time.time()
    t_start = t_last - wall_before
    bar = tqdm(total=cfg.steps, initial=step, disable=rank != 0, desc=f"train {arch}")
    while step < cfg.steps:
        lr, gamma = lr_at(step, cfg), gamma_at(step, cfg.gamma_ramp)
        for group in opt.param_groups:
            group["lr"] = lr
        inputs, gt = (t.to(device) for t in make_batch(data, cfg, rng))
        terms = step_losses(net, model, inputs, gt, cfg, gamma, fps_keep, rng)
        opt.zero_grad(set_to_none=True)
        terms["loss"].backward()
        opt.step()
        step += 1
        bar.update(1)
        if rank == 0 and step % cfg.log_every == 0:
            now = time.time()
            row = {"step": step, "lr": f"{lr:.3g}", "gamma": gamma,
                   **{k: f"{v.item():.6f}" for k, v in terms.items()},
                   "sec_per_step": f"{(now - t_last) / cfg.log_every:.3f}", "wall_s": f"{now - t_start:.1f}"}
            log.writerow([row[c] for c in columns])
            log_file.flush()
            bar.set_postfix(emd=f"{terms['emd_coarse'].item():.4f}", cd=f"{terms['cd_fine'].item():.4f}")
            t_last = now
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            states = rng_states(rng, device, world)  # every rank's, gathered (a collective)
            if rank == 0:
                _save_checkpoint(ckpt_path, model, opt, step, cfg, data.manifest, states)
    bar.close()
    log_file.close()
    if rank == 0:
        (out / "done.json").write_text(json.dumps({"steps": step, "wall_s": time.time() - t_start}))
    if world > 1:
        torch.distributed.destroy_process_group()
    return ckpt_path
