"""Load YAML profiles into ``ExperimentConfig``, with clear errors before any work starts.

A profile is a YAML mapping of values. ``extends: <profile>`` at its top inherits another
profile and overrides only the keys it lists (deep merge). A profile is named by a path,
or by its name under this folder (``smoke``, ``default``, ``experiments/table1`` or just
``table1`` for a sweep in ``experiments/``). The headline sweeps are in ``experiments/paper/``, the
finished studies' in ``experiments/studies/``; a sweep there is also found by its bare name
(``training_budget``, or ``experiments/training_budget`` as the studies' recorded commands wrote it
before the move) where that name is unique.
Command-line overrides use dotted keys: ``--set sim.image_size=32``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from configs.schema import ExperimentConfig, SweepConfig

CONFIG_DIR = Path(__file__).resolve().parent


class ConfigError(ValueError):
    """A config that cannot be used; the message names the file, the key and the problem."""


def available_profiles() -> list[str]:
    return sorted(
        str(p.relative_to(CONFIG_DIR).with_suffix("")) for p in CONFIG_DIR.rglob("*.yaml")
    )


def resolve_profile(name_or_path: str | Path, relative_to: Path | None = None) -> Path:
    """A profile's file: a path (tried next to ``relative_to`` first), or a profile or sweep name."""
    path = Path(name_or_path)
    if relative_to is not None and not path.is_absolute() and (relative_to / path).is_file():
        return (relative_to / path).resolve()
    if path.is_file():
        return path.resolve()
    found = _named(str(name_or_path))
    if len(found) > 1:
        kinds = ", ".join(f"configs/{p.relative_to(CONFIG_DIR)}" for p in found)
        raise ConfigError(f"{str(name_or_path)!r} names more than one config ({kinds}); name one by its path "
                          "under configs/, without .yaml")
    if found:
        return found[0]
    raise ConfigError(
        f"no config file or profile named {str(name_or_path)!r}; "
        f"profiles: {', '.join(available_profiles())}"
    )


def _named(name: str) -> list[Path]:
    """Every config file a name can mean: a profile (``smoke``), a path under configs/
    (``experiments/paper/table1_v2``), a sweep in ``experiments/`` (``table1``), or, by its bare
    name alone, a sweep in a subfolder of it (``training_budget``, also ``experiments/training_budget``)."""
    stem = name.removesuffix(".yaml")
    bare = stem.removeprefix("experiments/")
    candidates = [CONFIG_DIR / f"{stem}.yaml", CONFIG_DIR / "experiments" / f"{stem}.yaml"]
    if bare and "/" not in bare:
        candidates += [d / f"{bare}.yaml" for d in sorted((CONFIG_DIR / "experiments").iterdir()) if d.is_dir()]
    return list(dict.fromkeys(p for p in candidates if p.is_file()))


def _deep_merge(base: dict, update: Mapping) -> dict:
    out = dict(base)
    for k, v in update.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def read_profile(
    name_or_path: str | Path, _seen: tuple[Path, ...] = (), _relative_to: Path | None = None
) -> dict[str, Any]:
    """The raw mapping of a profile, with ``extends`` resolved."""
    path = resolve_profile(name_or_path, _relative_to)
    if path in _seen:
        raise ConfigError(f"{path}: 'extends' forms a cycle: {' -> '.join(map(str, (*_seen, path)))}")
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML: {err}") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path}: cannot be read: {err}") from None
    if raw is None:
        raise ConfigError(f"{path}: the file is empty; a config lists keys and values (or 'extends: default')")
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: a config must be a mapping of keys to values, got {type(raw).__name__}")
    parent = raw.pop("extends", None)
    if parent is not None:
        base = read_profile(parent, (*_seen, path), path.parent)
        raw = _deep_merge(base, raw)
    return raw


def apply_overrides(raw: dict, overrides: Iterable[str]) -> dict:
    """Apply ``key.sub=value`` overrides; values are parsed as YAML (``3``, ``[1, 2]``, ``true``)."""
    out = raw
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"override {item!r} must look like section.key=value")
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError as err:
            raise ConfigError(f"override {item!r}: value is not valid YAML: {err}") from None
        nested: Any = value
        for part in reversed(key.split(".")):
            nested = {part: nested}
        out = _deep_merge(out, nested)
    return out


def format_validation_error(err: ValidationError, source: str) -> str:
    lines = [f"{source}: invalid config"]
    for e in err.errors():
        key = ".".join(str(p) for p in e["loc"]) or "(top level)"
        if e["type"] == "extra_forbidden":
            lines.append(f"  {key}: unknown key")
        else:
            got = f" (got {e['input']!r})" if not isinstance(e.get("input"), dict) else ""
            lines.append(f"  {key}: {e['msg']}{got}")
    return "\n".join(lines)


def load_config(name_or_path: str | Path, overrides: Iterable[str] = ()) -> ExperimentConfig:
    """Load and validate a profile; raises :class:`ConfigError` with every problem listed."""
    source = str(name_or_path)
    raw = apply_overrides(read_profile(name_or_path), overrides)
    try:
        return ExperimentConfig.model_validate(raw)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, source)) from None


def is_sweep(name_or_path: str | Path) -> bool:
    """Whether a config file declares a sweep (a top-level ``sweep:`` mapping)."""
    try:
        return "sweep" in read_profile(name_or_path)
    except ConfigError:
        return False


def load_sweep(name_or_path: str | Path, overrides: Iterable[str] = ()) -> tuple[SweepConfig, list[ExperimentConfig]]:
    """Load a sweep and every cell's config (validated now, before any work starts).

    ``overrides`` (from ``--set``) apply to every cell, after the sweep's own. The base
    profile is resolved relative to the sweep file and stored by name when it lives in
    this folder, so a worker with another checkout path resolves it too.
    """
    path = resolve_profile(name_or_path)
    raw = read_profile(path)
    if set(raw) != {"sweep"}:
        raise ConfigError(f"{path}: a sweep file holds one top-level key, 'sweep' (got {sorted(raw)})")
    body = dict(raw["sweep"] or {})
    body["overrides"] = [*body.get("overrides", []), *overrides]
    try:
        sweep = SweepConfig.model_validate(body)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, str(path))) from None
    profile = resolve_profile(sweep.profile, path.parent)
    name = str(profile.relative_to(CONFIG_DIR).with_suffix("")) if profile.is_relative_to(CONFIG_DIR) else str(profile)
    sweep = sweep.model_copy(update={"profile": name})
    return sweep, expand(sweep)


def expand(sweep: SweepConfig) -> list[ExperimentConfig]:
    """The cells of a sweep, seed-major (so one seed's shared steps come first)."""
    cells = []
    for seed in sweep.seeds:
        for ratio in sweep.ratios:
            for fw in sweep.frameworks:
                where = f"sweep {sweep.name}, cell {fw} ratio {ratio} seed {seed}"
                try:
                    cells.append(load_config(sweep.profile, [*sweep.overrides, f"framework={fw}", f"ratio={ratio}",
                                                             f"seed={seed}"]))
                except ConfigError as err:
                    raise ConfigError(f"{where}: {err}") from None
    return cells
