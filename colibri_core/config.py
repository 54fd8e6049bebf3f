"""YAML configs (safe loading) into typed, validated pydantic models.

Every error is one line naming the file, the key and what was expected, e.g.::

    configs/robot.yaml: key 'max_velocity.translation_mm_s': expected a number > 0, got -1
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError

M = TypeVar("M", bound=BaseModel)


class ConfigError(ValueError):
    """A config file is missing, not YAML, or does not match its schema."""


class StrictModel(BaseModel):
    """Base of every config model: unknown keys are errors, values are validated on assignment."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False)


def repo_root() -> Path:
    """The checkout the packages were installed from (editable installs and source trees)."""
    return Path(__file__).resolve().parent.parent


def config_dir() -> Path:
    """The bundled ``configs/`` folder with the commented defaults."""
    d = repo_root() / "configs"
    if not d.is_dir():
        raise ConfigError(f"{d}: the bundled configs folder is missing (install from a checkout)")
    return d


def default_config_path(name: str) -> Path:
    """Path of a bundled default, e.g. ``default_config_path("robot.yaml")``."""
    p = config_dir() / name
    if not p.is_file():
        raise ConfigError(f"{p}: bundled default config not found")
    return p


MODELS_DIR_ENV = "COLIBRIDOC_MODELS"


def default_models_dir() -> Path:
    """Where the shipped models are looked for when no path is given: ``$COLIBRIDOC_MODELS`` if set,
    else the checkout's ``models/``, else the installed package's copy (``colibri_core/models``, as
    package data of a wheel). May not exist yet; :func:`colibri_train.model_files.shipped_models_dir`
    checks and says so in one line."""
    env = os.environ.get(MODELS_DIR_ENV, "").strip()
    if env:
        return Path(env).expanduser()
    candidates = (repo_root() / "models", Path(__file__).resolve().parent / "models")
    return next((d for d in candidates if (d / "models.json").is_file()), candidates[0])


def _describe(err: dict) -> str:
    loc = ".".join(str(x) for x in err.get("loc", ())) or "<top level>"
    kind = err.get("type", "")
    inp = err.get("input")
    if kind == "extra_forbidden":
        return f"key '{loc}': unknown key (typo, or not valid here)"
    if kind == "missing":
        return f"key '{loc}': required key is missing"
    msg = err.get("msg", "invalid value")
    msg = msg.replace("Input should be", "expected").replace("Value error, ", "")
    if isinstance(inp, dict):  # a check across keys of a section: its message names them
        return f"key '{loc}': {msg}"
    shown = repr(inp)
    if len(shown) > 60:
        shown = shown[:57] + "..."
    return f"key '{loc}': {msg}, got {shown}"


def format_validation_error(exc: ValidationError, source: str) -> str:
    errs = exc.errors()
    return f"{source}: " + "; ".join(_describe(e) for e in errs)


def config_from_dict(data: Any, model: type[M], source: str = "<config>") -> M:
    """Validate a plain dict into ``model``; raises :class:`ConfigError` with one line."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping of keys at the top level, got {type(data).__name__}")
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, source)) from None


def read_yaml(path: str | Path) -> Any:
    """Safe-load a YAML file; one-line :class:`ConfigError` on any problem."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        with path.open("r", encoding="utf-8") as fh:
            return yaml.safe_load(fh)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(f"{path}: not valid YAML{where}: {problem}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file") from None


def deep_update(base: dict, overrides: dict) -> dict:
    """Recursive dict merge (overrides win); returns a new dict."""
    out = dict(base)
    for k, v in overrides.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_update(out[k], v)
        else:
            out[k] = v
    return out


def load_config(path: str | Path, model: type[M], overrides: dict | None = None) -> M:
    """Load ``path`` into ``model``; ``overrides`` (nested dict, e.g. from CLI flags) win."""
    data = read_yaml(path)
    if data is None:
        data = {}
    if overrides:
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping of keys at the top level")
        data = deep_update(data, overrides)
    return config_from_dict(data, model, source=str(path))


def dump_config(cfg: BaseModel) -> dict:
    """The fully resolved config as plain JSON-able data."""
    return cfg.model_dump(mode="json")


def save_config(cfg: BaseModel, path: str | Path) -> None:
    """Write a resolved config as YAML (atomically)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(yaml.safe_dump(dump_config(cfg), sort_keys=False), encoding="utf-8")
    tmp.replace(path)
