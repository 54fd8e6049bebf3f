"""An exported models folder (``colibri-train export``): ``models.json``, the ONNX files, the card.

The one reader of ``models.json`` for both runtimes (:mod:`colibri_infer.tep_detector`,
:mod:`colibri_infer.axis_regressor`) and for ``--init`` from an export. Needs only the standard
library (no torch, no onnx): the slim ``[dock]`` install uses it.

``models.json`` (format ``colibridoc-models``): ``format_version`` 2 adds a ``files`` table
(``{name: {"sha256", "size_bytes"}}``) beside the per-model sections (``tep``, ``pose``); version 1
folders carry the hash in each section (``"file"`` + ``"sha256"``), which is read the same way.
A loader reads a model file once, hashes exactly those bytes and refuses a mismatch with one line
(:func:`read_verified`); ONNX Runtime is then given the verified bytes, not the path.

The shipped models: :func:`colibri_core.config.default_models_dir` says where they are looked for;
:func:`shipped_models_dir` says, in one line, when there are none.
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

from colibri_core.config import MODELS_DIR_ENV, default_models_dir

MODELS_JSON = "models.json"
MODEL_CARD = "MODEL_CARD.md"
MODELS_FORMAT = "colibridoc-models"
MODELS_VERSION = 2
SHIPPED = "shipped"   # `--init shipped`, `--models shipped`: the shipped models folder
_SHA256 = re.compile(r"[0-9a-f]{64}")


class ModelFilesError(ValueError):
    """A models folder that is missing, unreadable, or whose files are not the ones it describes."""


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_models_json(export_dir: str | Path) -> dict:
    """``models.json`` of ``export_dir`` as a dict (format and version checked), else one line."""
    d = Path(export_dir)
    path = d / MODELS_JSON
    if not d.is_dir():
        raise ModelFilesError(f"{d}: models folder not found")
    if not path.is_file():
        raise ModelFilesError(f"{path}: not found ({d} is not a colibri-train export folder)")
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        first = str(exc).splitlines()[0][:120] if str(exc) else type(exc).__name__
        raise ModelFilesError(f"{path}: not readable JSON ({first})") from None
    if not isinstance(meta, dict) or meta.get("format") != MODELS_FORMAT:
        raise ModelFilesError(f"{path}: 'format' is not '{MODELS_FORMAT}'")
    version = meta.get("format_version")
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise ModelFilesError(f"{path}: 'format_version' must be a positive integer, got {version!r}")
    if version > MODELS_VERSION:
        raise ModelFilesError(f"{path}: format_version {version} is newer than this reader ({MODELS_VERSION})")
    return meta


def model_section(meta: dict, key: str, source: str | Path) -> dict:
    """The ``key`` section (``tep`` / ``pose``) with a plain ``file`` name, else one line."""
    sec = meta.get(key)
    if not isinstance(sec, dict):
        raise ModelFilesError(f"{source}: no '{key}' model in this export")
    check_file_name(sec.get("file"), f"{source}: '{key}.file'")
    return sec


def check_file_name(name, where: str) -> str:
    """A file name inside the folder (no folders, no '..'), else one line naming ``where``."""
    if not isinstance(name, str) or not name or name in (".", "..") or "/" in name or "\\" in name:
        raise ModelFilesError(f"{where}: expected a file name inside the models folder, got {name!r}")
    return name


def expected_sha256(meta: dict, name: str, source: str | Path) -> str:
    """The sha256 ``meta`` records for file ``name``: the ``files`` table (version 2), a section
    whose ``file`` is ``name`` (version 1), or ``meta`` itself when it is such a section (``pose.json``)."""
    candidates = []
    files = meta.get("files")
    if isinstance(files, dict) and isinstance(files.get(name), dict):
        candidates.append(files[name].get("sha256"))
    candidates += [v.get("sha256") for v in meta.values() if isinstance(v, dict) and v.get("file") == name]
    if meta.get("file") == name:
        candidates.append(meta.get("sha256"))
    found = [c for c in candidates if c is not None]
    if not found:
        raise ModelFilesError(f"{source}: no sha256 recorded for '{name}' (re-export with colibri-train export)")
    for c in found:
        if not isinstance(c, str) or not _SHA256.fullmatch(c):
            raise ModelFilesError(f"{source}: the sha256 recorded for '{name}' is not 64 hex digits: {c!r}")
    if len(set(found)) > 1:
        raise ModelFilesError(f"{source}: two different sha256 recorded for '{name}'")
    return found[0]


def _mismatch(path: Path, expected: str, found: str) -> ModelFilesError:
    return ModelFilesError(f"{path}: sha256 mismatch: models.json expects {expected}, the file has {found} "
                           "(changed after export; restore it or re-export)")


def read_verified(export_dir: str | Path, name: str, meta: dict, source: str | Path | None = None) -> bytes:
    """The bytes of ``export_dir/name`` after checking their sha256 against ``meta``."""
    path = Path(export_dir) / check_file_name(name, str(source or Path(export_dir) / MODELS_JSON))
    expected = expected_sha256(meta, name, source or Path(export_dir) / MODELS_JSON)
    if not path.is_file():
        raise ModelFilesError(f"{path}: model file missing (listed in {MODELS_JSON})")
    data = path.read_bytes()
    found = sha256_bytes(data)
    if found != expected:
        raise _mismatch(path, expected, found)
    return data


def verify_file(path: str | Path, expected: str) -> None:
    """Stream-hash ``path`` (e.g. a source checkpoint) against ``expected``; one line on a mismatch."""
    path = Path(path)
    if not path.is_file():
        raise ModelFilesError(f"{path}: file not found")
    found = sha256_file(path)
    if found != expected:
        raise _mismatch(path, expected, found)


def listed_files(meta: dict) -> list[str]:
    """Every file ``meta`` describes (the ``files`` table and the sections' ``file``), sorted."""
    names = set(meta["files"]) if isinstance(meta.get("files"), dict) else set()
    names |= {v["file"] for v in meta.values() if isinstance(v, dict) and isinstance(v.get("file"), str)}
    return sorted(names)


def verify_models_dir(export_dir: str | Path) -> dict[str, str]:
    """Check every file ``models.json`` lists; returns ``{name: sha256}``."""
    d = Path(export_dir)
    meta = read_models_json(d)
    source = d / MODELS_JSON
    out = {}
    for name in listed_files(meta):
        expected = expected_sha256(meta, check_file_name(name, f"{source}: 'files'"), source)
        verify_file(d / name, expected)
        out[name] = expected
    return out


def shipped_models_dir() -> Path:
    """The shipped models folder, or one line saying there is none (yet)."""
    d = default_models_dir()
    if not (d / MODELS_JSON).is_file():
        raise ModelFilesError(
            f"no shipped models: {d / MODELS_JSON} not found (fill it with `colibri-train export --tep CKPT "
            f"--pose CKPT --weights-dtype fp16 --out {d}`, set {MODELS_DIR_ENV}, or pass a models folder)")
    return d


def resolve_models_dir(path: str | Path | None) -> Path:
    """``path``, or the shipped models folder for ``None`` / ``"shipped"`` (one line when none)."""
    if path is None or str(path) == SHIPPED:
        return shipped_models_dir()
    return Path(path)
