"""colibri_gen.scratch: the renderers' per-process scratch folders and their cleanup."""

import os
import subprocess
import sys

from colibri_gen.config import GenConfig
from colibri_gen.scratch import make_scratch, remove_scratch, remove_stale_scratch


def _cfg(tmp_path) -> GenConfig:
    cfg = GenConfig()
    cfg.render.tmp_dir = str(tmp_path)
    return cfg


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_stale_folders_of_dead_processes_go_and_live_ones_stay(tmp_path):
    cfg = _cfg(tmp_path)
    mine = make_scratch(cfg)
    assert os.path.dirname(mine) == str(tmp_path) and f"colibri_gen_{os.getpid()}_" in mine
    dead = tmp_path / f"colibri_gen_{_dead_pid()}_abc"
    dead.mkdir()
    (dead / "passes.exr").write_bytes(b"x")
    other = tmp_path / "colibri_gen_notapid_x"   # not ours to judge: kept
    other.mkdir()
    remove_stale_scratch(cfg)
    assert os.path.isdir(mine) and not dead.exists() and other.exists()


def test_a_dead_workers_folder_is_removed_by_its_pid_alone(tmp_path):
    cfg = _cfg(tmp_path)
    pid = _dead_pid()
    gone, kept = tmp_path / f"colibri_gen_{pid}_a", tmp_path / f"colibri_gen_{pid + 1}_a"
    gone.mkdir()
    kept.mkdir()
    remove_scratch(pid, cfg)
    assert not gone.exists() and kept.exists()
