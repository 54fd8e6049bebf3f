"""The one local-pretrained-weights loader behind --encoder-weights and --backbone-weights."""

import pytest
import torch
import torchvision

from colibri_train.checkpoint import CheckpointError
from colibri_train.pose.model import BackboneWeightsError, build_pose_model, load_backbone_weights
from colibri_train.tep.model import build_tep_model, load_encoder_weights


@pytest.fixture(scope="module")
def resnet34_file(module_tmp):
    path = module_tmp("w") / "resnet34.pth"
    net = torchvision.models.resnet34(weights=None)
    torch.save({"state_dict": net.state_dict()}, path)  # wrapped, as many training scripts save
    return path, net.state_dict()


def test_same_file_loads_into_the_unet_encoder_and_the_axis_backbone(resnet34_file):
    path, ref = resnet34_file
    pose = build_pose_model()
    load_backbone_weights(pose, path)
    tep = build_tep_model({"model": {"encoder": "resnet34"}})
    load_encoder_weights(tep, path)
    for sd in (pose.backbone.state_dict(), tep.unet.encoder.state_dict()):
        assert torch.equal(sd["layer4.2.conv2.weight"], ref["layer4.2.conv2.weight"])


def test_wrong_architecture_and_missing_file_are_one_line(resnet34_file, tmp_path):
    small = tmp_path / "resnet18.pth"
    torch.save(torchvision.models.resnet18(weights=None).state_dict(), small)
    with pytest.raises(BackboneWeightsError, match="not ResNet34 backbone weights") as exc:
        load_backbone_weights(build_pose_model(), small)
    assert "\n" not in str(exc.value) and str(small) in str(exc.value)
    with pytest.raises(CheckpointError, match="encoder weights file not found"):
        load_encoder_weights(build_tep_model({"model": {"encoder": "resnet34"}}), tmp_path / "none.pth")
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a zip")
    with pytest.raises(CheckpointError, match="not a readable state dict"):
        load_encoder_weights(build_tep_model({"model": {"encoder": "resnet34"}}), garbage)
