"""Fixtures shared by the test modules."""
import pytest
import torch

from cststereo.models import create_model, save_checkpoint


@pytest.fixture(scope="module")
def init_ckpt(tmp_path_factory):
    """A random-weight raft_stereo_tiny checkpoint (seed 0) to start training runs from."""
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "init.safetensors"
    save_checkpoint(path, create_model("raft_stereo_tiny"), step=0)
    return str(path)
