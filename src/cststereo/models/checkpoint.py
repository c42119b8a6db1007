"""Checkpoints: the project's self-describing .safetensors files and the authors' .pth files.

* :func:`save_checkpoint` writes weights + JSON metadata (model name, config, step, metrics,
  package version, extra) into ONE .safetensors file, atomically (temp file + ``os.replace``).
* :func:`load_checkpoint` reads (a) those files, rebuilding the model from the metadata, or
  (b) a plain state dict (the authors' ``.pth``, ``module.`` prefixes stripped by
  :func:`map_raft_stereo_keys`) into a registered configuration, with clear errors for
  missing/unexpected keys and shape mismatches (naming the registered configs that would fit).
* A bare name such as ``"raft_stereo_tiny-synth"`` resolves to ``cststereo/assets/<name>.safetensors``.
* :func:`seeded_state_dict` is the documented weight generator of the parity fixtures.
"""
from __future__ import annotations

import json
import math
import os
import struct
import tempfile
import warnings
import zlib
from pathlib import Path
from typing import Any, Mapping

import torch
from torch import nn

from cststereo.errors import ConfigError, FileFormatError

METADATA_KEY = "cststereo"
FORMAT_VERSION = 1
ASSETS_DIR = Path(__file__).resolve().parent.parent / "assets"
_WRAPPER_KEYS = ("state_dict", "model", "model_state_dict", "net")


# ---------------------------------------------------------------------- names and paths
def shipped_checkpoints() -> list[str]:
    """Names of the checkpoints shipped in the package's assets directory."""
    if not Path(ASSETS_DIR).is_dir():
        return []
    return sorted(p.stem for p in Path(ASSETS_DIR).glob("*.safetensors"))


def resolve_checkpoint(name_or_path: str | os.PathLike) -> Path:
    """An existing file path, or a shipped checkpoint name -> ``assets/<name>.safetensors``."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    text = str(name_or_path)
    if os.sep not in text and "/" not in text and path.suffix not in (".pth", ".pt", ".safetensors"):
        asset = Path(ASSETS_DIR) / f"{text}.safetensors"
        if asset.is_file():
            return asset
    shipped = ", ".join(shipped_checkpoints()) or "(none)"
    raise FileFormatError(f"checkpoint {text!r} not found: no such file and no shipped checkpoint of that "
                          f"name (shipped: {shipped})")


# ---------------------------------------------------------------------- saving
def save_checkpoint(path: str | os.PathLike, model: nn.Module, *, step: int = 0,
                    metrics: Mapping[str, Any] | None = None, extra: Mapping[str, Any] | None = None) -> Path:
    """Write ``model``'s weights and metadata to ``path`` (.safetensors), atomically.

    The metadata (JSON under the ``"cststereo"`` key of the safetensors header) holds the model
    name and config (enough for ``create_model(name, **config)``), ``step``, ``metrics``, ``extra``
    and the package version. ``metrics``/``extra`` must be JSON-serialisable.
    """
    from safetensors.torch import save_file

    import cststereo

    name, config = getattr(model, "name", ""), getattr(model, "config", None)
    if not name or config is None:
        raise ConfigError("save_checkpoint needs a StereoModel with .name and .config (use create_model)")
    meta = {"format": FORMAT_VERSION, "model": name, "config": config, "step": int(step),
            "metrics": dict(metrics or {}), "extra": dict(extra or {}), "cststereo_version": cststereo.__version__,
            "torch_version": torch.__version__}
    try:
        header = {METADATA_KEY: json.dumps(meta)}
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"save_checkpoint: metrics/extra must be JSON-serialisable ({exc})") from None
    # clone: the duplicated norm3/downsample.1 registrations share memory, which safetensors refuses
    tensors = {k: v.detach().to("cpu").contiguous().clone() for k, v in model.state_dict().items()}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; a checkpoint gets the mode of any new file
    try:
        save_file(tensors, tmp, metadata=header)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


# ---------------------------------------------------------------------- reading
def _kind(path: Path) -> str:
    """'safetensors' or 'torch', from the file's first bytes; FileFormatError otherwise."""
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(9)
    if len(head) == 9 and head[8:9] == b"{":
        (n,) = struct.unpack("<Q", head[:8])
        if 8 + n > size:
            raise FileFormatError(f"{path}: truncated safetensors file (header of {n} bytes, file of {size})")
        return "safetensors"
    if head[:4] == b"PK\x03\x04" or head[:1] == b"\x80":
        return "torch"
    raise FileFormatError(f"{path}: neither a safetensors nor a PyTorch checkpoint (first bytes {head[:8]!r})")


def _read_safetensors(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt", device="cpu") as fh:
            header = fh.metadata() or {}
            tensors = {k: fh.get_tensor(k) for k in fh.keys()}
    except Exception as exc:  # safetensors raises its own error types for damaged files
        raise FileFormatError(f"{path}: unreadable safetensors file ({exc})") from None
    return tensors, header


def _read_torch(path: Path) -> dict[str, torch.Tensor]:
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise FileFormatError(f"{path}: unreadable PyTorch checkpoint ({type(exc).__name__}: "
                              f"{str(exc).splitlines()[0] if str(exc) else ''}); only plain state dicts of "
                              "tensors load (weights_only=True)") from None
    for key in _WRAPPER_KEYS:
        if isinstance(obj, dict) and isinstance(obj.get(key), dict) and not isinstance(obj.get(key), torch.Tensor):
            if all(isinstance(v, torch.Tensor) for v in obj[key].values()):
                obj = obj[key]
                break
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise FileFormatError(f"{path}: expected a state dict (name -> tensor), got {type(obj).__name__}")
    return obj


def _parse_meta(path: Path, header: dict[str, str]) -> dict[str, Any] | None:
    if METADATA_KEY not in header:
        return None
    try:
        return json.loads(header[METADATA_KEY])
    except json.JSONDecodeError as exc:
        raise FileFormatError(f"{path}: damaged cststereo metadata ({exc})") from None


def read_checkpoint_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """The metadata dict of a project checkpoint (model, config, step, metrics, extra, versions).

    A plain state dict (.pth or foreign .safetensors) gives ``{"model": None, ...}`` with the
    number of tensors under ``"num_tensors"``.
    """
    path = resolve_checkpoint(path)
    if _kind(path) == "safetensors":
        header, n = _read_safetensors_header(path)
        meta = _parse_meta(path, header)
        if meta is not None:
            return meta
    else:
        n = len(_read_torch(path))
    return {"model": None, "config": None, "num_tensors": n}


def _read_safetensors_header(path: Path) -> tuple[dict[str, str], int]:
    """The metadata header and the number of tensors, without reading the tensors."""
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt", device="cpu") as fh:
            return dict(fh.metadata() or {}), len(list(fh.keys()))
    except Exception as exc:
        raise FileFormatError(f"{path}: unreadable safetensors file ({exc})") from None


# ---------------------------------------------------------------------- what a checkpoint was trained on
def train_scale(meta: Mapping[str, Any] | None) -> float | None:
    """The image scale a (self-)trained checkpoint was trained at, from its metadata, or None.

    ``extra["train_scale"]`` when recorded; else, for a self-trained checkpoint, the ``scale``
    option of its unlabelled datasets (``selftrain_config.data.datasets[*].kwargs.scale``, or the
    flat ``datasets`` of checkpoints saved before the config was grouped; 1 for a reader that
    takes a scale and was given none). None when unknown or when the datasets differ.
    """
    extra = (meta or {}).get("extra") or {}
    if isinstance(extra.get("train_scale"), (int, float)):
        return float(extra["train_scale"])
    scales = set(dataset_scales(meta) or ())
    return scales.pop() if len(scales) == 1 else None


def dataset_scales(meta: Mapping[str, Any] | None) -> list[float] | None:
    """The ``scale`` of each unlabelled dataset of a self-trained checkpoint that has the option (1
    for a reader that takes a scale and was given none), or None when unknown."""
    cfg = ((meta or {}).get("extra") or {}).get("selftrain_config")
    if not isinstance(cfg, Mapping):
        return None
    from cststereo.data.registry import dataset_options

    data = cfg.get("data") if isinstance(cfg.get("data"), Mapping) else cfg
    out = []
    for spec in data.get("datasets") or ():
        if not isinstance(spec, Mapping):
            return None
        kw = spec.get("kwargs") or {}
        if isinstance(kw.get("scale"), (int, float)):
            out.append(float(kw["scale"]))
            continue
        try:
            takes_scale = "scale" in dataset_options(str(spec.get("name")))
        except KeyError:
            return None
        if takes_scale:
            out.append(1.0)
    return out or None


def predict_scale(meta: Mapping[str, Any] | None) -> tuple[float, str] | None:
    """(the scale a checkpoint is meant to predict at, why), or None (then 1).

    ``extra["predict_scale"]`` when recorded (self-training records it: the largest scale its
    unlabelled images were self-trained at, where its students measured best, docs/recipes.md);
    else the scale it was trained at (:func:`train_scale`), else the largest of its unlabelled
    datasets' scales (checkpoints self-trained at several scales before it was recorded)."""
    extra = (meta or {}).get("extra") or {}
    s = extra.get("predict_scale")
    if isinstance(s, (int, float)) and not isinstance(s, bool) and s > 0:
        return float(s), "the prediction scale recorded in its metadata"
    single = train_scale(meta)
    if single is not None:
        return single, "the scale it was self-trained at (train_scale in its metadata)"
    scales = dataset_scales(meta)
    if scales:
        return max(scales), (f"the largest of the scales it was self-trained at "
                             f"({', '.join(f'{x:g}' for x in sorted(set(scales)))})")
    return None


def trained_disp_range(meta: Mapping[str, Any] | None, _depth: int = 0) -> tuple[float, float, str] | None:
    """(lo, hi, what) px: the disparities the checkpoint's labelled training data covered, at the
    network's working scale, or None when the metadata does not tell.

    Known for supervised training on synthetic data (``train_config``: each dataset's preset
    ``disp_range_at(width)``, widened by the augmentation's random rescaling). A self-trained
    checkpoint learnt from its own pseudo-labels: the range of its ``init`` checkpoint is used.
    """
    extra = (meta or {}).get("extra") or {}
    rng = extra.get("trained_disp_range")
    if isinstance(rng, (list, tuple)) and len(rng) == 2:
        return float(rng[0]), float(rng[1]), "recorded in the checkpoint"
    tcfg = extra.get("train_config")
    if isinstance(tcfg, Mapping) and tcfg.get("datasets"):
        from cststereo.data.synthetic import get_preset

        lo, hi, names = math.inf, -math.inf, []
        for spec in tcfg["datasets"]:
            if not isinstance(spec, Mapping) or spec.get("name") != "synthetic":
                return None  # a labelled dataset whose range the metadata does not give
            kw = spec.get("kwargs") or {}
            try:
                preset = get_preset(kw.get("preset", "source"))
            except ConfigError:
                return None
            size = kw.get("size") or (128, 256)
            a, b = preset.disp_range_at(int(size[1]))
            lo, hi = min(lo, a), max(hi, b)
            names.append(f"synthetic {preset.name!r} at {int(size[0])}x{int(size[1])} (HxW)")
        aug = tcfg.get("augment") or {}
        if isinstance(aug, Mapping):
            lo *= 2.0 ** min(0.0, float(aug.get("min_log2_scale", 0.0) or 0.0))
            hi *= 2.0 ** max(0.0, float(aug.get("max_log2_scale", 0.0) or 0.0))
        return lo, hi, "supervised training on " + ", ".join(dict.fromkeys(names))
    scfg = extra.get("selftrain_config")
    if isinstance(scfg, Mapping) and scfg.get("init") and _depth < 4:
        try:
            init_meta = read_checkpoint_metadata(scfg["init"])
        except (FileFormatError, OSError, ConfigError):
            return None
        found = trained_disp_range(init_meta, _depth + 1)
        if found is not None:
            return found[0], found[1], f"{found[2]} (the pretraining of its --init {scfg['init']})"
    return None


# ---------------------------------------------------------------------- key mapping and checks
def map_raft_stereo_keys(state_dict: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Map the authors' RAFT-Stereo state dict names to ours.

    Our module names are the authors', so the only change is dropping the ``module.`` prefix
    that ``nn.DataParallel`` adds to every key of their releases.
    """
    out = {}
    for key, value in state_dict.items():
        out[key[len("module."):] if key.startswith("module.") else key] = value
    return out


def _shapes(sd: Mapping[str, torch.Tensor]) -> dict[str, tuple[int, ...]]:
    return {k: tuple(v.shape) for k, v in sd.items()}


def matching_configs(state_dict: Mapping[str, torch.Tensor]) -> list[str]:
    """Registered model names whose parameters have exactly these keys and shapes."""
    from cststereo.models.registry import create_model, list_models

    want = _shapes(state_dict)
    found = []
    for name in list_models():
        try:
            with torch.device("meta"):  # no memory, no initialisation cost
                shapes = _shapes(create_model(name).state_dict())
        except Exception:  # a model that cannot be built on the meta device is simply not suggested
            continue
        if shapes == want:
            found.append(name)
    return found


def _first(names: list[str], n: int = 5) -> str:
    more = f", ... (+{len(names) - n})" if len(names) > n else ""
    return ", ".join(names[:n]) + more


def _hint(state_dict: Mapping[str, torch.Tensor]) -> str:
    fits = matching_configs(state_dict)
    return f"; the checkpoint fits model {' or '.join(repr(f) for f in fits)}" if fits else ""


def check_compatible(model: nn.Module, state_dict: Mapping[str, torch.Tensor], *, strict: bool) -> None:
    """Raise ConfigError on shape mismatches (always) and missing/unexpected keys (when strict)."""
    have, want = _shapes(model.state_dict()), _shapes(state_dict)
    label = getattr(model, "name", "") or type(model).__name__
    for key in sorted(set(have) & set(want)):
        if have[key] != want[key]:
            raise ConfigError(f"checkpoint does not fit model {label!r}: {key} has shape {list(want[key])} in the "
                              f"checkpoint but {list(have[key])} in the model{_hint(state_dict)}")
    missing, unexpected = sorted(set(have) - set(want)), sorted(set(want) - set(have))
    if not (missing or unexpected):
        return
    msg = (f"checkpoint does not fit model {label!r}: {len(missing)} missing key(s)"
           f"{' (' + _first(missing) + ')' if missing else ''}, {len(unexpected)} unexpected key(s)"
           f"{' (' + _first(unexpected) + ')' if unexpected else ''}")
    if strict:
        raise ConfigError(msg + _hint(state_dict))
    warnings.warn(msg, stacklevel=3)


# ---------------------------------------------------------------------- loading
def _build(model: Any, meta: dict[str, Any] | None, state_dict: Mapping[str, torch.Tensor], path: Path):
    from cststereo.models.registry import create_model, create_stored_model

    if meta is not None:
        if isinstance(model, str) and model != meta["model"]:
            raise ConfigError(f"{path} holds a {meta['model']!r} model, not {model!r}; pass model={meta['model']!r} "
                              "or model=None")
        if isinstance(model, nn.Module):
            return model
        return create_stored_model(meta["model"], meta["config"])
    if isinstance(model, nn.Module):
        return model
    if isinstance(model, str):
        return create_model(model)
    fits = matching_configs(state_dict)
    if len(fits) == 1:
        return create_model(fits[0])
    raise ConfigError(f"{path} is a plain state dict without model metadata: pass model=<name> "
                      f"({'it fits ' + ' or '.join(fits) if fits else 'it fits no registered configuration'})")


def load_checkpoint(path: str | os.PathLike, model: str | nn.Module | None = None, device: str | torch.device = "cpu",
                    strict: bool = True, max_disp: int | None = None) -> nn.Module:
    """Load a checkpoint and return the model in eval mode on ``device``.

    path: a project .safetensors file, an authors' .pth / plain state dict, or a shipped name.
    model: None (project files: rebuilt from the metadata; plain state dicts: the one registered
        configuration whose keys and shapes fit), a registered name, or a model instance to fill.
        For project files a different name is an error.
    strict: require exactly the model's keys (shape mismatches are always an error).
    max_disp: a geometry volume range (px) to run the loaded model with instead of its own
        (``set_max_disp``; models with a volume only, IGEV-Stereo and Selective-IGEV).
    """
    path = resolve_checkpoint(path)
    meta = None
    if _kind(path) == "safetensors":
        state_dict, header = _read_safetensors(path)
        meta = _parse_meta(path, header)
    else:
        state_dict = _read_torch(path)
    if meta is None:
        state_dict = map_raft_stereo_keys(state_dict)
    net = _build(model, meta, state_dict, path)
    check_compatible(net, state_dict, strict=strict)
    net.load_state_dict(state_dict, strict=strict)
    if meta is not None:
        net.checkpoint_meta = meta
    if max_disp is not None:
        if not hasattr(net, "set_max_disp"):
            raise ConfigError(f"a geometry volume's range (max_disp={max_disp}: volume_max_disp in selftrain, "
                              f"model_kwargs.max_disp in train) is for models with a volume (IGEV-Stereo, "
                              f"Selective-IGEV); {os.fspath(path)!r} holds a {type(net).__name__}: leave it unset")
        net.set_max_disp(max_disp)
    return net.to(device).eval()


# ---------------------------------------------------------------------- fixture weights
def seeded_tensor(key: str, shape: tuple[int, ...], dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Deterministic pseudo-random value of state-dict entry ``key`` (the parity fixture's generator).

    Seed: ``torch.Generator().manual_seed(zlib.crc32(canonical.encode()))`` where ``canonical`` is
    ``key`` with ``downsample.1.`` replaced by ``norm3.`` (two names of one tensor in RAFT-style
    ResidualBlocks, so both get the same value), then draw a standard
    normal tensor ``n`` of ``shape`` (float32) and return, by key name and rank:
    integer dtypes (num_batches_tracked) -> zeros; ``*running_var`` -> 0.5 + |n| / 2;
    ``*running_mean`` -> 0.1 n; other 1-D ``*weight`` (norm scales) -> 1 + 0.1 n; other 1-D
    (biases) -> 0.05 n; >= 2-D (conv weights) -> n / sqrt(fan_in), fan_in = prod(shape[1:]).
    """
    if not dtype.is_floating_point:
        return torch.zeros(shape, dtype=dtype)
    canonical = key.replace("downsample.1.", "norm3.")
    gen = torch.Generator().manual_seed(zlib.crc32(canonical.encode()))
    n = torch.randn(shape, generator=gen, dtype=torch.float32)
    if key.endswith("running_var"):
        out = 0.5 + n.abs() / 2
    elif key.endswith("running_mean"):
        out = 0.1 * n
    elif len(shape) == 1:
        out = 1 + 0.1 * n if key.endswith("weight") else 0.05 * n
    else:
        out = n / math.sqrt(math.prod(shape[1:]))
    return out.to(dtype)


def seeded_state_dict(spec: Mapping[str, tuple[tuple[int, ...], str]]) -> dict[str, torch.Tensor]:
    """``{key: (shape, dtype name)}`` -> ``{key: seeded_tensor(key, shape, dtype)}`` (see there)."""
    return {k: seeded_tensor(k, tuple(shape), getattr(torch, dtype)) for k, (shape, dtype) in spec.items()}
