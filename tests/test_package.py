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


def test_colibri_dock_and_colibri_infer_import_nothing_from_colibri_train():
    """The runtime's perception dependency is the torch-free colibri_infer package (the layout shows
    what the slim [dock] install needs): importing the rig's modules and the model runtimes loads no
    colibri_train module, and no colibri_dock / colibri_infer source imports one at its top."""
    code = (
        "import sys, colibri_dock.cli, colibri_dock.cli_docking, colibri_dock.perception.learned,"
        " colibri_infer.tep_detector, colibri_infer.axis_regressor, colibri_infer.model_files;"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('colibri_train', 'torch')];"
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)
    for pkg in ("colibri_dock", "colibri_infer"):
        for path in (ROOT / pkg).rglob("*.py"):
            lines = path.read_text().splitlines()
            top = [line for line in lines if line.startswith(("from colibri_train", "import colibri_train"))]
            assert not top, (path, top)


def test_every_cli_lists_its_commands():
    for script in ("colibri-gen", "colibri-train", "colibri-dock"):
        exe = Path(sys.executable).parent / script
        out = subprocess.run([str(exe), "--help"], capture_output=True, text=True, cwd=ROOT)
        assert out.returncode == 0, out.stderr
        assert "Usage" in out.stdout and "Commands" in out.stdout, out.stdout


def test_the_wheel_ships_the_bundled_configs_and_finds_them_without_the_checkout(tmp_path):
    """A wheel built from the tracked files holds every configs/*.yaml as colibri_core/configs/...,
    and the installed package (unpacked, first on sys.path, run from elsewhere) finds its
    defaults there: the rig install needs no checkout (.ci/wheel_smoke.sh runs the commands)."""
    import tarfile
    import zipfile

    files = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                           capture_output=True, check=True).stdout.decode().split("\0")
    src = tmp_path / "src"
    with tarfile.open(tmp_path / "src.tar", "w") as tar:
        for f in filter(None, files):
            if (ROOT / f).exists() or (ROOT / f).is_symlink():
                tar.add(ROOT / f, arcname=f, recursive=False)
    with tarfile.open(tmp_path / "src.tar") as tar:
        tar.extractall(src, filter="tar")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation", "-w",
                    str(tmp_path / "dist"), str(src)], check=True, capture_output=True)
    wheel = next((tmp_path / "dist").glob("colibridoc-*.whl"))
    names = set(zipfile.ZipFile(wheel).namelist())
    bundled = {p.relative_to(ROOT / "configs").as_posix() for p in (ROOT / "configs").rglob("*.yaml")}
    assert bundled and {f"colibri_core/configs/{b}" for b in bundled} <= names
    zipfile.ZipFile(wheel).extractall(tmp_path / "site")
    code = (f"import sys; sys.path.insert(0, {str(tmp_path / 'site')!r});"
            "from colibri_core.config import config_dir, default_config_path;"
            "from colibri_gen.config import resolve_path;"
            "print(config_dir()); print(default_config_path('dock/default.yaml'));"
            "print(resolve_path('configs/camera.yaml'))")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True)
    lines = out.stdout.split()
    site = tmp_path / "site" / "colibri_core" / "configs"
    assert lines == [str(site), str(site / "dock" / "default.yaml"), str(site / "camera.yaml")], out.stdout
