"""Model registry: ``register_model(name)``, ``create_model(name, **overrides)``, ``list_models()``.

A registered builder is a callable taking keyword overrides and returning a
:class:`~cststereo.models.base.StereoModel`. ``create_model`` stamps the registered name on the
model, so ``create_model(model.name, **model.config)`` rebuilds the same architecture.
"""
from __future__ import annotations

import inspect
from typing import Any, Callable

from cststereo.errors import ConfigError

_REGISTRY: dict[str, Callable[..., Any]] = {}
_DOCS: dict[str, str] = {}


def register_model(name: str, *, doc: str = "") -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorator registering a model builder (a function or class taking keyword overrides)."""

    def deco(builder: Callable[..., Any]) -> Callable[..., Any]:
        if name in _REGISTRY and _REGISTRY[name] is not builder:
            raise ConfigError(f"model name {name!r} is already registered")
        _REGISTRY[name] = builder
        _DOCS[name] = doc or (inspect.getdoc(builder) or "").split("\n")[0]
        return builder

    return deco


def list_models() -> list[str]:
    """Names of every registered model, sorted."""
    return sorted(_REGISTRY)


def model_doc(name: str) -> str:
    """The one-line description of a registered model."""
    _lookup(name)
    return _DOCS[name]


def _lookup(name: str) -> Callable[..., Any]:
    if name not in _REGISTRY:
        known = ", ".join(list_models()) or "(none)"
        raise ConfigError(f"unknown model {name!r}; known models: {known}")
    return _REGISTRY[name]


def create_model(name: str, **overrides: Any):
    """Build the registered model ``name`` with constructor keyword ``overrides``.

    Unknown names and unknown override keys raise :class:`ConfigError` listing what is allowed.
    """
    model = _lookup(name)(**overrides)
    model.name = name
    return model


def create_stored_model(name: str, config: dict[str, Any]):
    """Rebuild a model from a stored ``(name, config)``, as written by ``save_checkpoint``.

    Options the stored config lacks were added after it was written; they take the model class's
    constructor default, which by this project's rule keeps the old behaviour, and not the
    preset's current value (a preset may have moved on, e.g. the tiny IGEV presets' narrower
    ``feature_width``), so old checkpoints keep loading into the architecture they were trained as.
    """
    builder = _lookup(name)
    cls = getattr(builder, "model_class", None)
    if cls is not None:
        params = inspect.signature(cls.__init__).parameters
        missing = {k: p.default for k, p in params.items()
                   if k != "self" and k not in config and p.default is not inspect.Parameter.empty}
        config = {**missing, **config}
    return create_model(name, **config)


def check_overrides(cls: type, overrides: dict[str, Any]) -> None:
    """Raise :class:`ConfigError` if ``overrides`` holds a key that ``cls.__init__`` does not take."""
    params = inspect.signature(cls.__init__).parameters
    kinds = (inspect.Parameter.KEYWORD_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
    allowed = [name for name, p in params.items() if name != "self" and p.kind in kinds]
    unknown = sorted(set(overrides) - set(allowed))
    if unknown:
        raise ConfigError(
            f"{cls.__name__}: unknown option(s) {', '.join(unknown)}; allowed: {', '.join(sorted(allowed))}"
        )


def preset_builder(cls: type, preset: dict[str, Any], doc: str = "") -> Callable[..., Any]:
    """A registrable builder: ``cls(**preset, **overrides)``, unknown override keys refused."""

    def build(**overrides: Any):
        check_overrides(cls, overrides)
        return cls(**{**preset, **overrides})

    build.model_class = cls
    build.__doc__ = doc or f"{cls.__name__} preset"
    return build
