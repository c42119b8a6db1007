"""Stereo models: registry, the common adapter, RAFT-Stereo, checkpoints.

    from cststereo.models import create_model, list_models, load_checkpoint
    model = create_model("raft_stereo_tiny")
    out = model(left, right)          # StereoOutput, disp B,1,H,W positive px
"""
from cststereo.models.base import StereoModel, centred_padding
from cststereo.models.registry import create_model, list_models, model_doc, register_model
from cststereo.models import raft_stereo as _raft_stereo  # noqa: F401  (registers the presets)
from cststereo.models.raft_stereo import RAFTStereo
from cststereo.models import crestereo as _crestereo  # noqa: F401  (registers the presets)
from cststereo.models.crestereo import CREStereo
from cststereo.models.checkpoint import (
    load_checkpoint,
    map_raft_stereo_keys,
    read_checkpoint_metadata,
    resolve_checkpoint,
    save_checkpoint,
)

__all__ = [
    "CREStereo",
    "RAFTStereo",
    "StereoModel",
    "centred_padding",
    "create_model",
    "list_models",
    "load_checkpoint",
    "map_raft_stereo_keys",
    "model_doc",
    "read_checkpoint_metadata",
    "register_model",
    "resolve_checkpoint",
    "save_checkpoint",
]
