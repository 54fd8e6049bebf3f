"""YAML configs (safe loading) into typed, validated pydantic models.

Every error is one line naming the file, the key and what was expected, e.g.::

    configs/robot.yaml: key 'max_velocity.translation_mm_s': expected a number > 0, got -1
"""

from __future__ import annotations

import os
import types
import typing
from collections.abc import Iterable
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar, Union

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError, field_validator

M = TypeVar("M", bound=BaseModel)


class ConfigError(ValueError):
    """A config file is missing, not YAML, or does not match its schema."""


def _admits_bool(annotation: Any) -> bool:
    """True when a field of this type may hold ``true``/``false`` (bool, Any, a Literal of a bool, ...)."""
    if annotation in (bool, Any, object) or isinstance(annotation, TypeVar):
        return True
    origin = typing.get_origin(annotation)
    if origin is Annotated:
        return _admits_bool(typing.get_args(annotation)[0])
    if origin in (Union, types.UnionType):
        return any(_admits_bool(a) for a in typing.get_args(annotation))
    if origin is Literal:
        return any(isinstance(a, bool) for a in typing.get_args(annotation))
    return False


def _expected(annotation: Any, scalar: bool) -> str | None:
    """What a numeric field expects, or None when it holds no number (pydantic's own message then)."""
    text = str(annotation)
    if "float" in text:
        return "a number" if scalar else "numbers"
    if "int" in text:
        return "an integer" if scalar else "integers"
    return None


def _item_types(annotation: Any, value: Any) -> list[Any]:
    """The annotations of the items of a list/tuple (or the values of a mapping) ``value``."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin is Annotated:
        return _item_types(args[0], value)
    if origin in (Union, types.UnionType):
        return [t for a in args for t in _item_types(a, value)]
    if isinstance(value, dict):
        return [args[1]] if origin is dict and len(args) == 2 else []
    if origin is tuple and args and args[-1] is not Ellipsis:
        return list(args)
    if origin in (list, tuple, set, frozenset) and args:
        return [args[0]]
    return []


def bool_where_number(value: Any, annotation: Any) -> bool:
    """True when ``value`` holds a boolean where ``annotation`` allows none (``count: true``:
    pydantic would read it as 1). Nested models check their own fields."""
    if isinstance(value, bool):
        return not _admits_bool(annotation)
    if isinstance(value, list | tuple | dict):
        item_types = _item_types(annotation, value)
        if not item_types or any(isinstance(t, type) and issubclass(t, BaseModel) for t in item_types):
            return False
        item_ann = Union[tuple(item_types)] if len(item_types) > 1 else item_types[0]  # noqa: UP007
        items = value.values() if isinstance(value, dict) else value
        return any(bool_where_number(v, item_ann) for v in items)
    return False


class StrictModel(BaseModel):
    """Base of every config model: unknown keys are errors, values are validated on assignment,
    a boolean is not a number (``count: true`` is an error, not 1) and a number is finite
    (``.nan`` / ``.inf`` are errors: no setting means "unlimited" by infinity)."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False, allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _no_bool_as_number(cls, value: Any, info) -> Any:
        field = cls.model_fields.get(info.field_name) if info.field_name else None
        if field is not None and bool_where_number(value, field.annotation):
            expected = _expected(field.annotation, isinstance(value, bool))
            if expected is not None:
                raise ValueError(f"expected {expected}, not true/false")
        return value


def repo_root() -> Path:
    """The checkout the packages were installed from (editable installs and source trees)."""
    return Path(__file__).resolve().parent.parent


def config_dir() -> Path:
    """The bundled defaults: ``colibri_core/configs`` (package data in a wheel; in the checkout a
    link to the top-level ``configs/``, so both paths name the same files)."""
    d = Path(__file__).resolve().parent / "configs"
    if not d.is_dir():
        d = repo_root() / "configs"
    if not d.is_dir():
        raise ConfigError(f"{Path(__file__).parent / 'configs'}: the bundled configs folder is missing "
                          "(a broken install: reinstall colibridoc)")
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
    package data of a wheel). May not exist yet; :func:`colibri_infer.model_files.shipped_models_dir`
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


def one_line(text: str) -> str:
    """``text`` with its line breaks and other control characters escaped (user data in an error)."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


def format_validation_error(exc: ValidationError, source: str) -> str:
    errs = exc.errors()
    return one_line(f"{source}: " + "; ".join(_describe(e) for e in errs))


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


_SAFE_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml: the same safe subset, ~20x faster


def read_yaml(path: str | Path) -> Any:
    """Safe-load a YAML file; one-line :class:`ConfigError` on any problem."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        with path.open("r", encoding="utf-8") as fh:
            return yaml.load(fh, Loader=_SAFE_LOADER)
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


def parse_sets(items: Iterable[str]) -> dict:
    """``--set a.b=VALUE`` items as a nested override dict (values parsed as YAML)."""
    out: dict = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE, e.g. augment.p_blur=0.5")
        key, raw = item.split("=", 1)
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError:
            value = raw
        set_key(out, tuple(key.strip().split(".")), value)
    return out


def set_key(d: dict, path: tuple[str, ...], value: Any) -> None:
    """``d[path[0]][path[1]]... = value``, making the inner dicts."""
    node = d
    for i, p in enumerate(path[:-1]):
        node = node.setdefault(p, {})
        if not isinstance(node, dict):
            raise ValueError(f"config key {'.'.join(path)}: {'.'.join(path[:i + 1])} is set to a value, not a section")
    node[path[-1]] = value


def load_config(path: str | Path, model: type[M], overrides: dict | None = None, upgrade=None) -> M:
    """Load ``path`` into ``model``; ``overrides`` (nested dict, e.g. from CLI flags) win.
    ``upgrade(dict) -> dict`` brings a file of an older shape to today's before the overrides."""
    data = read_yaml(path)
    if data is None:
        data = {}
    if upgrade is not None and isinstance(data, dict):
        data = upgrade(data)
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
