"""Packaging contracts: console scripts, slim dock extra, no heavy imports in colibri_dock."""

import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_dock_extra_does_not_pull_blender_or_torch():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    deps = " ".join(meta["dependencies"] + meta["optional-dependencies"]["dock"]).lower()
    assert "bpy" not in deps and "torch" not in deps
    assert any(d.startswith("numpy") and "<2" in d for d in meta["dependencies"])
    assert "bpy==5.0.1" in meta["optional-dependencies"]["gen"]
    assert set(meta["scripts"]) == {"colibri-gen", "colibri-train", "colibri-dock"}


def test_importing_colibri_dock_imports_neither_bpy_nor_torch():
    code = (
        "import sys, colibri_dock, colibri_dock.cli, colibri_core.camera, colibri_core.rotations;"
        "bad = [m for m in ('bpy', 'torch', 'torchvision', 'segmentation_models_pytorch') if m in sys.modules];"
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


def test_every_cli_lists_its_commands():
    for script in ("colibri-gen", "colibri-train", "colibri-dock"):
        exe = Path(sys.executable).parent / script
        out = subprocess.run([str(exe), "--help"], capture_output=True, text=True, cwd=ROOT)
        assert out.returncode == 0, out.stderr
        assert "Usage" in out.stdout and "Commands" in out.stdout, out.stdout
