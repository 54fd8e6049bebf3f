"""Untrained tiny TEP + pose checkpoints, exported with ``colibri-train export`` into OUT (for the
wheel smoke test: ``colibri-dock run --models OUT`` from the slim install). Needs torch."""

import subprocess
import sys
from pathlib import Path

import torch

from colibri_train.checkpoint import save_checkpoint
from colibri_train.pose.model import AxisNet
from colibri_train.tep.model import build_tep_model


def main(out: Path) -> None:
    work = out.parent / (out.name + ".ckpt")
    work.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    tep_cfg = {"model": {"encoder": "resnet18", "decoder_channels": [16, 16, 16, 16, 16]}, "image_size": [96, 54]}
    save_checkpoint(work / "tep.pt", task_name="tep", model=build_tep_model(tep_cfg), step=0, epoch=0,
                    config=tep_cfg, metrics={})
    pose_cfg = {"model": {"hidden": 32}, "crop": {"size_px": 48, "input_size": 32, "reference_width": None}}
    save_checkpoint(work / "pose.pt", task_name="pose", model=AxisNet(hidden=32), step=0, epoch=0,
                    config=pose_cfg, metrics={})
    exe = Path(sys.executable).parent / "colibri-train"
    subprocess.run([str(exe), "export", "--tep", str(work / "tep.pt"), "--pose", str(work / "pose.pt"),
                    "--out", str(out)], check=True)


if __name__ == "__main__":
    main(Path(sys.argv[1]))
