"""Shared pytest setup: keep CPU use small (2 cores shared) and plotting headless; the helper
modules beside this file (``train_fixtures``, ``export_fixtures``, ``pose_fixtures``,
``fuzz_properties``) importable from every test folder (the tree mirrors the packages)."""

import os
import shutil
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("OMP_NUM_THREADS", "1")


def pytest_configure(config):
    try:
        import torch
    except ImportError:
        return
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def module_tmp(tmp_path_factory, request):
    """``module_tmp(name)``: a new folder for one test module's shared fixtures, removed when that
    module's tests are done (kept where one of them failed, as ``tmp_path``'s). Their checkpoints and
    exports are ~100 MB each: kept to the end of the session (``tmp_path_factory.mktemp``'s way) the
    suite held ~9 GB and filled CI's disk."""
    made: list[Path] = []
    failed_before = request.session.testsfailed

    def make(name: str) -> Path:
        made.append(tmp_path_factory.mktemp(name))
        return made[-1]

    yield make
    if request.session.testsfailed == failed_before:
        for path in made:
            shutil.rmtree(path, ignore_errors=True)
