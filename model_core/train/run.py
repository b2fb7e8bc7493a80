"""What both trainers (``completion.py``, ``scene.py``) do the same way around their loops: torchrun's processes
(``dist_setup``), every rank's random state in the checkpoint (``rng_states``) and back (``resume``), checkpoints
written atomically with their sha256 (``save_atomic``), and a resumed run's CSV log trimmed to its checkpoint and
its clock continued (``continue_log``)."""

from __future__ import annotations

import csv
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from model_core.train import checks


def rng_states(rng: np.random.Generator, device: torch.device, world: int) -> list[dict[str, Any]]:
    """Every rank's random state, in rank order: its numpy generator (data order, subsets), torch's CPU generator
    and, on CUDA, its device's generator. With ``world > 1`` this is a collective: every rank calls it at the same
    step (at each checkpoint), rank 0 saves the list."""
    own: dict[str, Any] = {"numpy": rng.bit_generator.state, "torch": torch.get_rng_state()}
    if device.type == "cuda":
        own["cuda"] = torch.cuda.get_rng_state(device)
    if world == 1:
        return [own]
    states: list[Any] = [None] * world
    torch.distributed.all_gather_object(states, own)
    return states


def resume(ckpt_path: Path, model: nn.Module, opt: torch.optim.Optimizer, device: torch.device, rank: int = 0,
           world: int = 1, seed: int | None = None) -> tuple[int, np.random.Generator | None]:
    """Load model and optimiser state from ``ckpt_path`` when it exists: (the step to continue from (0 without),
    this rank's numpy generator as the checkpoint left it, or None).

    When the checkpoint holds the random states of as many ranks as are running now (``rng_states``), torch's
    generators are set back too, so the resumed run draws exactly what an uninterrupted one would have drawn; with
    None (an older checkpoint, another number of processes, or a ``seed`` other than the checkpoint's config's: a
    continuation asked for a new data order) the caller reseeds from the step."""
    if not ckpt_path.exists():
        return 0, None
    checks.check_digest(ckpt_path, "out")  # a damaged checkpoint, not one to go on from
    ckpt = torch.load(ckpt_path, map_location=device, weights_only=False)
    model.load_state_dict(ckpt["model"])
    opt.load_state_dict(ckpt["optimizer"])
    states = ckpt.get("rng")
    same_seed = seed is None or (ckpt.get("train_config") or {}).get("seed") == seed
    if not same_seed or not isinstance(states, list) or len(states) != world:
        return int(ckpt["step"]), None
    own = states[rank]
    rng = np.random.default_rng()
    rng.bit_generator.state = own["numpy"]
    torch.set_rng_state(own["torch"].cpu())
    if device.type == "cuda" and "cuda" in own:
        torch.cuda.set_rng_state(own["cuda"].cpu(), device)
    return int(ckpt["step"]), rng


def dist_setup() -> tuple[int, int, torch.device]:
    """(rank, world size, device); initialises torch.distributed when launched by torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if torch.cuda.is_available():
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        device = torch.device("cuda", local)
    else:
        device = torch.device("cpu")
    if world > 1:
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return rank, world, device


def trim_log(path: Path, step: int) -> int:
    """Drop the rows of a resumed run's ``train_log.csv`` past ``step``, the checkpoint it resumes from: they were
    logged by steps whose work was lost, and the resumed run logs those steps again. A row cut short by the
    interruption (no line end, or no step) goes too. Returns how many rows went; the file is rewritten atomically,
    and only when something goes. The step is the first column (both trainers)."""
    if not path.exists() or not path.stat().st_size:
        return 0

    def keep(line: str) -> bool:
        first = line.split(",", 1)[0]
        return line.endswith("\n") and first.isdigit() and int(first) <= step

    lines = path.read_text().splitlines(keepends=True)
    kept = lines[:1] + [ln for ln in lines[1:] if keep(ln)]
    if len(kept) < len(lines):
        from model_core.cli import write_atomic

        write_atomic(path, "".join(kept))
    return len(lines) - len(kept)


def logged_wall_s(path: Path) -> float:
    """The ``wall_s`` of a log's last row (0 without one): a resumed run counts its wall time on from there, so the
    column stays the run's own clock across interruptions (the time between the last checkpoint and the
    interruption, lost, is not counted)."""
    if not path.exists() or not path.stat().st_size:
        return 0.0
    rows = list(csv.reader(path.read_text().splitlines()))
    if len(rows) < 2 or "wall_s" not in rows[0] or not rows[-1]:
        return 0.0
    try:
        return float(rows[-1][rows[0].index("wall_s")])
    except (IndexError, ValueError):  # a row cut short by the interruption: the clock starts again
        return 0.0


def continue_log(path: Path, step: int, rank: int = 0) -> float:
    """Ready a run's ``train_log.csv`` for a run starting at ``step`` (0 or a checkpoint's): rank 0 drops the rows
    past it (``trim_log``; at 0, those of a run stopped before its first checkpoint). Returns the wall time the run's
    clock goes on from (``logged_wall_s``; 0 for a run from step 0)."""
    if rank == 0 and (dropped := trim_log(path, step)):
        print(f"{path.name}: dropped {dropped} rows logged after the step-{step} checkpoint")
    return logged_wall_s(path) if step else 0.0


def save_atomic(path: Path, state: dict) -> None:
    """``torch.save`` to a file beside ``path``, then rename it into place: an interrupted save never leaves a
    broken checkpoint (both trainers write theirs this way). The file's sha256 goes beside it, in ``<path>.sha256``,
    which ``checks.load_torch`` compares: torch itself reads a tensor whose bytes were damaged without a word."""
    from model_core.cli import write_atomic
    from model_core.pipelines.manifest import sha256_file

    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    digest = sha256_file(tmp)
    os.replace(tmp, path)
    write_atomic(checks.digest_path(path), digest + "\n")
