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


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist with ``--dist loadgroup`` (``make test``) the tests that read the quick
    demo's run go to one worker, so the demo runs once and not once per worker."""
    for item in items:
        if "quick_demo" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.xdist_group("quick_demo"))


@pytest.fixture(scope="session")
def quick_demo(tmp_path_factory):
    """The output folder of one ``cststereo demo --quick`` run end to end (about a minute): the
    demo's tests read it, and the help examples' test checks its ``--quick`` example against it."""
    from cststereo.cli import main

    out = tmp_path_factory.mktemp("demo") / "out"
    assert main(["demo", "--quick", "--out", str(out), "--no-progress"]) == 0
    return out
