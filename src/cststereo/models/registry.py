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

    build.__doc__ = doc or f"{cls.__name__} preset"
    return build
