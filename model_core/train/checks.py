"""Checks of what the training, export and evaluation commands are given, done before any long work.

Each raises ``ValueError`` with one line that names the input (a config key, a path) and what was expected:
config files (:func:`read_toml`, :func:`build_config`, :func:`check_ranges`), checkpoints (:func:`load_torch`),
run folders that are resumed (:func:`check_resume`), dataset folders (:func:`check_dataset`) and JSON inputs
(:func:`read_json`).
"""

from __future__ import annotations

import json
import math
import pickle
import tomllib
import types
import typing
import zipfile
from dataclasses import fields
from pathlib import Path
from typing import Any

# ------------------------------------------------------------------------------------------------------------------
# config files


def read_toml(path: str | Path | None) -> dict[str, Any]:
    """The tables of TOML file ``path`` (``{}`` for None); a missing or malformed file is a ``ValueError``."""
    if path is None:
        return {}
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"config: no such file {p}; expected a TOML file with [train] and [model] tables")
    try:
        raw = tomllib.loads(p.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"config: {p} is not valid TOML: {e}") from None
    return raw


def config_tables(raw: dict[str, Any], allowed: set[str], path: str | Path | None = None) -> None:
    """Raise unless every top-level entry of ``raw`` is one of the ``allowed`` tables, as a table."""
    where = f" in {path}" if path else ""
    unknown = sorted(set(raw) - allowed)
    if unknown:
        raise ValueError(f"config: unknown tables {unknown}{where}; expected some of "
                         f"{sorted(f'[{a}]' for a in allowed)}")
    for name in allowed & set(raw):
        if not isinstance(raw[name], dict):
            raise ValueError(f"config: {name!r}{where} must be a [{name}] table, got {raw[name]!r}")


def _type_name(tp: Any) -> str:
    return tp.__name__ if typing.get_origin(tp) is None and hasattr(tp, "__name__") else str(tp)


def _matches(value: Any, tp: Any) -> bool:
    """Whether a TOML value (lists for tuples) fits the annotation ``tp``; unknown annotations accept anything."""
    origin = typing.get_origin(tp)
    if tp is Any:
        return True
    if tp is type(None):
        return value is None
    if tp is bool:
        return isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if tp is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if tp is str:
        return isinstance(value, str)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            return False
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_matches(v, args[0]) for v in value)
        return len(value) == len(args) and all(_matches(v, a) for v, a in zip(value, args, strict=True))
    if origin in (typing.Union, types.UnionType):
        return any(_matches(value, a) for a in typing.get_args(tp))
    return True


def _tupled(v: Any) -> Any:
    return tuple(_tupled(x) for x in v) if isinstance(v, list | tuple) else v


def build_config(cls: type, table: dict[str, Any], what: str) -> Any:
    """``cls(**table)`` (lists become tuples) after checking that every key is a field of ``cls`` and every value
    has its field's type; ``what`` names the table in the messages (e.g. "train")."""
    names = {f.name for f in fields(cls)}
    bad = set(table) - names
    if bad:
        raise ValueError(f"config: unknown keys {sorted(bad)} in [{what}]; expected some of {sorted(names)}")
    hints = typing.get_type_hints(cls)
    for k, v in table.items():
        if k in hints and not _matches(v, hints[k]):
            raise ValueError(f"config: [{what}] {k}: expected {_type_name(hints[k])}, got {v!r}")
    try:
        return cls(**{k: _tupled(v) for k, v in table.items()})
    except (TypeError, ValueError) as e:  # a dataclass's own __post_init__ check
        msg = str(e)
        raise ValueError(msg if msg.startswith("config:") else f"config: [{what}] {msg}") from None


# ------------------------------------------------------------------------------------------------------------------
# value ranges


def is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def at_least(what: str, name: str, value: Any, minimum: float, integer: bool = True) -> None:
    """Raise unless ``value`` is a finite number (an int when ``integer``) >= ``minimum``."""
    kind = "an integer" if integer else "a number"
    ok = is_number(value) and (isinstance(value, int) or not integer) and value >= minimum
    if not ok:
        raise ValueError(f"config: [{what}] {name}: expected {kind} >= {minimum:g}, got {value!r}")


def above(what: str, name: str, value: Any, bound: float, upper: float | None = None) -> None:
    """Raise unless ``value`` is a finite number > ``bound`` (and <= ``upper`` when given)."""
    ok = is_number(value) and value > bound and (upper is None or value <= upper)
    if not ok:
        rng = f"> {bound:g}" + ("" if upper is None else f" and <= {upper:g}")
        raise ValueError(f"config: [{what}] {name}: expected a number {rng}, got {value!r}")


def check_ranges(cfg: Any, what: str, positive: tuple[str, ...] = (), non_negative: tuple[str, ...] = (),
                 positive_float: tuple[str, ...] = (), non_negative_float: tuple[str, ...] = ()) -> None:
    """Integers >= 1 (``positive``) or >= 0, numbers > 0 (``positive_float``) or >= 0, of dataclass ``cfg``."""
    for n in positive:
        at_least(what, n, getattr(cfg, n), 1)
    for n in non_negative:
        at_least(what, n, getattr(cfg, n), 0)
    for n in positive_float:
        above(what, n, getattr(cfg, n), 0.0)
    for n in non_negative_float:
        at_least(what, n, getattr(cfg, n), 0.0, integer=False)


def check_model_ranges(cfg: Any, what: str = "model") -> None:
    """Generic bounds for a network config: every number finite; a size (an int, or an int in a tuple) >= 1 and a
    float > 0, except in a field whose default is 0 (an option that is off), where >= 0 is enough."""

    def numbers(value: Any) -> list[Any]:
        if isinstance(value, tuple):
            return [x for v in value for x in numbers(v)]
        return [] if isinstance(value, bool) or not isinstance(value, int | float) else [value]

    for f in fields(cfg):
        default = f.default
        off = isinstance(default, int | float) and not isinstance(default, bool) and default == 0
        for x in numbers(getattr(cfg, f.name)):
            if isinstance(x, int):
                at_least(what, f.name, x, 0 if off else 1)
            elif off:
                at_least(what, f.name, x, 0.0, integer=False)
            else:
                above(what, f.name, x, 0.0)


# ------------------------------------------------------------------------------------------------------------------
# files


def digest_path(path: str | Path) -> Path:
    """Where a checkpoint's sha256 is kept: ``<path>.sha256`` (written by ``train.run.save_atomic``)."""
    p = Path(path)
    return p.with_name(p.name + ".sha256")


def check_digest(path: str | Path, what: str) -> None:
    """ValueError when ``path`` has a ``.sha256`` beside it that its bytes do not match (a checkpoint damaged
    after it was written); a checkpoint without one (written before 2026-12-25, or copied alone) is not checked."""
    from model_core.pipelines.manifest import sha256_file

    sidecar = digest_path(path)
    if not sidecar.is_file():
        return
    expected = sidecar.read_text().strip()
    actual = sha256_file(path)
    if actual != expected:
        raise ValueError(f"{what}: {path} does not match its checksum in {sidecar.name} (sha256 {actual[:12]}..., "
                         f"recorded {expected[:12]}...): the file was damaged after it was written; expected the "
                         "file as saved (or delete the .sha256 to load it anyway)")


def load_torch(path: str | Path, what: str, expected: str, weights_only: bool = True) -> dict[str, Any]:
    """The dict saved with ``torch.save`` at ``path``; ``ValueError`` for a missing file, a folder, a file torch
    cannot read, or one that holds no dict. ``what`` names the argument, ``expected`` describes a good file."""
    import torch

    p = Path(path)
    if not p.exists():
        raise ValueError(f"{what}: no such file {p}; expected {expected}")
    if not p.is_file():
        raise ValueError(f"{what}: {p} is a folder; expected {expected}")
    check_digest(p, what)
    try:
        obj = torch.load(p, map_location="cpu", weights_only=weights_only)
    except (pickle.UnpicklingError, zipfile.BadZipFile, EOFError, RuntimeError, KeyError, ValueError,
            AttributeError, ImportError, IndexError, TypeError, UnicodeDecodeError) as e:
        first = (str(e).strip().splitlines() or [""])[0][:120]
        raise ValueError(f"{what}: {p} is not a readable torch checkpoint ({type(e).__name__}: {first}); "
                         f"expected {expected}") from None
    if not isinstance(obj, dict):
        raise ValueError(f"{what}: {p} holds a {type(obj).__name__}, not a checkpoint dict; expected {expected}")
    return obj


def read_json(path: str | Path, what: str) -> Any:
    """The JSON in file ``path``; ``ValueError`` naming ``what`` when it is missing or malformed."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{what}: no such file {p}; expected a JSON file")
    try:
        return json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{what}: {p} is not valid JSON: {e}") from None


def check_dataset(root: str | Path, splits: tuple[str, ...], kind: str) -> dict[str, Any]:
    """The manifest of dataset folder ``root`` (``kind`` "cars" | "scenes") after checking that it exists and lists
    each of ``splits``; reads only manifest.json (the shards are loaded later)."""
    p = Path(root)
    build = f"build it with `python -m model_core.data {kind}`"
    if not p.is_dir():
        raise ValueError(f"data: no such folder {p}; expected a {kind} dataset folder ({build})")
    manifest = p / "manifest.json"
    if not manifest.is_file():
        raise ValueError(f"data: no manifest.json in {p}; expected a {kind} dataset folder ({build})")
    m = read_json(manifest, "data")
    key = "shards" if kind == "cars" else "files"
    have = m.get(key) if isinstance(m, dict) else None
    if not isinstance(have, dict):
        raise ValueError(f"data: {manifest} has no '{key}' table; expected a {kind} dataset manifest ({build})")
    for split in splits:
        if not have.get(split):
            raise ValueError(f"data: split {split!r} has no {key} in {p}; have {sorted(have)}")
    return m


# ------------------------------------------------------------------------------------------------------------------
# resumed runs


def _plain(v: Any) -> Any:
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v


def config_differences(old: dict[str, Any], new: dict[str, Any], defaults: dict[str, Any] | None = None) -> list[str]:
    """``"key: old -> new"`` for every key whose value differs (a key missing on one side takes ``defaults``)."""
    defaults = defaults or {}
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = _plain(old.get(k, defaults.get(k))), _plain(new.get(k, defaults.get(k)))
        if a != b:
            out.append(f"{k}: {a!r} -> {b!r}")
    return out


def check_resume(out_dir: str | Path, model_config: dict[str, Any], defaults: dict[str, Any] | None = None,
                 extra: dict[str, Any] | None = None) -> dict[str, Any] | None:
    """The checkpoint ``out_dir/last.pt`` that a run would resume (None when there is none), after checking that it
    is a checkpoint of the same network: the same ``model_config`` (``arch`` included; keys missing from an older
    checkpoint take ``defaults``) and the same ``extra`` entries (e.g. the weak supervision's variant). A run folder
    of another network or config is an error, never mixed into the new run."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out: {out} is a file; expected a run folder (new or to resume)")
    path = out / "last.pt"
    if not path.exists():
        return None
    ckpt = load_torch(path, "out", "a run folder whose last.pt is a training checkpoint", weights_only=False)
    old = ckpt.get("model_config")
    if not isinstance(old, dict) or "model" not in ckpt or "step" not in ckpt:
        raise ValueError(f"out: {path} is not a training checkpoint (no model, model_config or step); "
                         "expected a new folder or a run of the same network")
    if old.get("arch") != model_config.get("arch"):
        raise ValueError(f"out: {out} holds a {old.get('arch')!r} run; expected a new folder or a "
                         f"{model_config.get('arch')!r} run to resume")
    diff = config_differences(old, model_config, defaults)
    if diff:
        raise ValueError(f"out: {out} holds a run with another [model] config ({'; '.join(diff)}); expected the "
                         "same [model] table to resume it, or a new folder (init_from to warm-start from it)")
    for key, want in (extra or {}).items():  # e.g. {"weak": {"variant": "pe"}}: compares the keys given
        got = ckpt.get(key)
        if isinstance(want, dict) and isinstance(got, dict):
            diff = config_differences({k: got.get(k) for k in want}, want)
        else:
            diff = [] if got == want else [f"{key}: {got!r} -> {want!r}"]
        if diff:
            raise ValueError(f"out: {out} holds another run ({'; '.join(diff)}); expected the same to resume it, "
                             "or a new folder")
    return ckpt
