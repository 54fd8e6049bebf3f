"""Shared pytest setup: keep CPU use small (2 cores shared) and plotting headless; the helper
modules beside this file (``train_fixtures``, ``export_fixtures``, ``pose_fixtures``,
``fuzz_properties``) importable from every test folder (the tree mirrors the packages)."""

import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("OMP_NUM_THREADS", "1")


def pytest_configure(config):
    try:
        import torch
    except ImportError:
        return
    torch.set_num_threads(1)
