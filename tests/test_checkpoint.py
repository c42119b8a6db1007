"""Checkpoints: project .safetensors round trip, authors' .pth loading, errors, shipped names."""
from __future__ import annotations

import os

import pytest
import torch

import cststereo
from cststereo.errors import ConfigError, FileFormatError
from cststereo.models import checkpoint as ckpt
from cststereo.models import create_model, load_checkpoint, read_checkpoint_metadata, save_checkpoint


def pair(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    left = torch.rand(1, 3, 32, 64, generator=g) * 255
    return left, torch.roll(left, shifts=-2, dims=3)


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    m = create_model("raft_stereo_tiny", eval_iters=3, corr_implementation="alt").eval()
    with torch.no_grad():  # non-default values in every entry, so a skipped key would show
        for p in m.parameters():
            p.add_(0.01 * torch.randn_like(p))
    return m


def same_weights(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return set(sa) == set(sb) and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_round_trip_restores_model_config_and_outputs(tiny, tmp_path):
    path = save_checkpoint(tmp_path / "m.safetensors", tiny, step=7, metrics={"epe": 1.5},
                           extra={"note": "unit test"})
    assert sorted(os.listdir(tmp_path)) == ["m.safetensors"]  # single file, no temp left over
    meta = read_checkpoint_metadata(path)
    assert (meta["model"], meta["step"], meta["metrics"], meta["extra"]) == (
        "raft_stereo_tiny", 7, {"epe": 1.5}, {"note": "unit test"})
    assert meta["config"] == tiny.config and meta["cststereo_version"] == cststereo.__version__
    loaded = load_checkpoint(path)
    assert (loaded.name, loaded.config, loaded.training) == ("raft_stereo_tiny", tiny.config, False)
    assert loaded.corr_implementation == "alt" and loaded.eval_iters == 3
    assert same_weights(tiny, loaded)
    left, right = pair()
    with torch.no_grad():
        a, b = tiny(left, right), loaded(left, right)
    assert all(torch.equal(x, y) for x, y in zip(a.disp_iters, b.disp_iters)) and len(b.disp_iters) == 3


def test_round_trip_into_a_given_instance_and_name(tiny, tmp_path):
    path = save_checkpoint(tmp_path / "m.safetensors", tiny)
    target = create_model("raft_stereo_tiny", eval_iters=3, corr_implementation="alt")
    assert load_checkpoint(path, model=target) is target and same_weights(tiny, target)
    assert same_weights(tiny, load_checkpoint(path, model="raft_stereo_tiny"))
    with pytest.raises(ConfigError, match="holds a 'raft_stereo_tiny' model, not 'raft_stereo_realtime'"):
        load_checkpoint(path, model="raft_stereo_realtime")


def test_save_is_atomic(tiny, tmp_path, monkeypatch):
    path = save_checkpoint(tmp_path / "m.safetensors", tiny, step=1)
    before = path.read_bytes()

    def broken(tensors, filename, metadata=None):
        with open(filename, "wb") as fh:
            fh.write(b"partial")
        raise OSError("disk full")

    import safetensors.torch

    monkeypatch.setattr(safetensors.torch, "save_file", broken)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, tiny, step=2)
    assert path.read_bytes() == before and sorted(os.listdir(tmp_path)) == ["m.safetensors"]


def test_saved_checkpoint_has_the_mode_of_any_new_file(tiny, tmp_path):
    """The temp file behind the atomic write is 0600; the checkpoint must not keep that mode."""
    old = os.umask(0o022)
    try:
        path = save_checkpoint(tmp_path / "m.safetensors", tiny, step=1)
        plain = tmp_path / "plain"
        plain.write_bytes(b"")
    finally:
        os.umask(old)
    assert path.stat().st_mode & 0o777 == plain.stat().st_mode & 0o777 == 0o644


def test_metadata_must_be_json(tiny, tmp_path):
    with pytest.raises(ConfigError, match="JSON"):
        save_checkpoint(tmp_path / "m.safetensors", tiny, extra={"bad": object()})
    assert not os.listdir(tmp_path)


def test_authors_pth_with_module_prefix(tiny, tmp_path):
    path = tmp_path / "authors.pth"
    torch.save({"module." + k: v for k, v in tiny.state_dict().items()}, path)
    loaded = load_checkpoint(path, model="raft_stereo_tiny")
    assert same_weights(tiny, loaded) and not loaded.training
    assert same_weights(tiny, load_checkpoint(path))  # keys and shapes identify the preset
    assert read_checkpoint_metadata(path) == {"model": None, "config": None, "num_tensors": len(tiny.state_dict())}


def test_wrong_configuration_names_key_shapes_and_the_fitting_model(tiny, tmp_path):
    path = tmp_path / "tiny.pth"
    torch.save({"module." + k: v for k, v in tiny.state_dict().items()}, path)
    with pytest.raises(ConfigError) as info:
        load_checkpoint(path, model="raft_stereo_realtime")
    msg = str(info.value)
    assert "has shape [" in msg and "in the checkpoint but [" in msg and "fits model 'raft_stereo_tiny'" in msg
    key = msg.split(": ")[1].split(" has shape")[0]
    want = create_model("raft_stereo_realtime").state_dict()[key].shape
    assert str(list(tiny.state_dict()[key].shape)) in msg and str(list(want)) in msg


def test_missing_and_unexpected_keys(tiny, tmp_path):
    sd = dict(tiny.state_dict())
    dropped = sorted(k for k in sd if k.startswith("update_block.mask."))
    for k in dropped:
        del sd[k]
    sd["extra.weight"] = torch.zeros(3)
    path = tmp_path / "partial.pth"
    torch.save(sd, path)
    with pytest.raises(ConfigError, match=rf"{len(dropped)} missing key\(s\) \(update_block.mask.0.bias.*"
                                          r"1 unexpected key\(s\) \(extra.weight\)"):
        load_checkpoint(path, model="raft_stereo_tiny")
    with pytest.warns(UserWarning, match="missing"):
        loaded = load_checkpoint(path, model="raft_stereo_tiny", strict=False)
    assert torch.equal(loaded.cnet.conv1.weight, tiny.cnet.conv1.weight)


@pytest.mark.parametrize("damage", ["garbage", "truncated_safetensors", "truncated_pth", "not_a_state_dict",
                                    "empty"])
def test_corrupt_files_raise_file_format_error(tiny, tmp_path, damage):
    good_st = save_checkpoint(tmp_path / "good.safetensors", tiny)
    good_pth = tmp_path / "good.pth"
    torch.save(tiny.state_dict(), good_pth)
    bad = tmp_path / "bad.bin"
    if damage == "garbage":
        bad.write_bytes(b"this is not a checkpoint at all")
    elif damage == "truncated_safetensors":
        bad.write_bytes(good_st.read_bytes()[: good_st.stat().st_size // 2])
    elif damage == "truncated_pth":
        bad.write_bytes(good_pth.read_bytes()[: good_pth.stat().st_size // 2])
    elif damage == "not_a_state_dict":
        torch.save([1, 2, 3], bad)
    else:
        bad.write_bytes(b"")
    with pytest.raises(FileFormatError):
        load_checkpoint(bad, model="raft_stereo_tiny")


def test_damaged_metadata_and_missing_file(tiny, tmp_path):
    from safetensors.torch import save_file

    path = tmp_path / "meta.safetensors"
    save_file({"x": torch.zeros(1)}, str(path), metadata={"cststereo": "{not json"})
    with pytest.raises(FileFormatError, match="metadata"):
        read_checkpoint_metadata(path)
    with pytest.raises(FileFormatError, match="not found"):
        load_checkpoint(tmp_path / "nope.safetensors")


def test_shipped_names_resolve_in_assets(tiny, tmp_path, monkeypatch):
    monkeypatch.setattr(ckpt, "ASSETS_DIR", tmp_path)
    save_checkpoint(tmp_path / "raft_stereo_tiny-test.safetensors", tiny, step=3)
    assert ckpt.shipped_checkpoints() == ["raft_stereo_tiny-test"]
    loaded = load_checkpoint("raft_stereo_tiny-test")
    assert same_weights(tiny, loaded) and read_checkpoint_metadata("raft_stereo_tiny-test")["step"] == 3
    with pytest.raises(FileFormatError, match="shipped: raft_stereo_tiny-test"):
        load_checkpoint("raft_stereo_tiny-other")


def test_safetensors_without_metadata_loads_like_a_state_dict(tiny, tmp_path):
    from safetensors.torch import save_file

    path = tmp_path / "foreign.safetensors"
    save_file({"module." + k: v.clone().contiguous() for k, v in tiny.state_dict().items()}, str(path))
    assert same_weights(tiny, load_checkpoint(path, model="raft_stereo_tiny"))


def test_seeded_weights_are_deterministic_and_alias_consistent():
    spec = {"a.downsample.1.weight": ((4,), "float32"), "a.norm3.weight": ((4,), "float32"),
            "b.running_var": ((5,), "float32"), "c.weight": ((3, 2, 3, 3), "float32"),
            "d.num_batches_tracked": ((), "int64")}
    one, two = ckpt.seeded_state_dict(spec), ckpt.seeded_state_dict(spec)
    assert all(torch.equal(one[k], two[k]) for k in spec)
    assert torch.equal(one["a.downsample.1.weight"], one["a.norm3.weight"])
    assert bool((one["b.running_var"] >= 0.5).all()) and one["d.num_batches_tracked"].dtype == torch.int64
    assert 0.5 < float(one["c.weight"].std()) * 18 ** 0.5 < 2  # std ~ 1/sqrt(fan_in)
