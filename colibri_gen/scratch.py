"""The renderers' per-process scratch folders (the pass EXR each render writes and reads back).

One folder per renderer process, ``colibri_gen_<pid>_<random>`` under ``render.tmp_dir`` (default
``/dev/shm`` where there is one, else the system's temp folder): :func:`make_scratch` creates it,
:func:`remove_scratch` removes a dead worker's, :func:`remove_stale_scratch` every folder whose
process no longer exists (workers killed before they could clean up).
"""

from __future__ import annotations

import glob
import os
import shutil
import tempfile

from colibri_gen.config import GenConfig

PREFIX = "colibri_gen_"


def scratch_base(cfg: GenConfig) -> str | None:
    """Where renderers put their per-process scratch folder (None: the system's temp folder)."""
    return cfg.render.tmp_dir or ("/dev/shm" if os.path.isdir("/dev/shm") else None)


def make_scratch(cfg: GenConfig, base: str | None = None) -> str:
    """A new scratch folder for this process under ``base`` (default :func:`scratch_base`)."""
    return tempfile.mkdtemp(prefix=f"{PREFIX}{os.getpid()}_", dir=base or scratch_base(cfg))


def _folders(cfg: GenConfig, pid: int | None = None) -> list[str]:
    base = scratch_base(cfg) or tempfile.gettempdir()
    return glob.glob(os.path.join(base, f"{PREFIX}{'*' if pid is None else int(pid)}_*"))


def remove_scratch(pid: int, cfg: GenConfig) -> None:
    """Remove the scratch folder of a (dead) renderer process ``pid``."""
    for d in _folders(cfg, pid):
        shutil.rmtree(d, ignore_errors=True)


def remove_stale_scratch(cfg: GenConfig) -> None:
    """Remove scratch folders left by renderer processes that no longer exist (killed workers)."""
    for d in _folders(cfg):
        try:
            pid = int(os.path.basename(d)[len(PREFIX):].split("_")[0])
        except ValueError:
            continue
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            shutil.rmtree(d, ignore_errors=True)
        except PermissionError:
            continue
