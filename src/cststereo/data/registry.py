"""One registry for every dataset reader: ``build_dataset(name, **kwargs)``."""
from __future__ import annotations

from typing import Callable

from cststereo.errors import ConfigError

_DATASETS: dict[str, Callable] = {}
_DOCS: dict[str, str] = {}


def register_dataset(name: str, doc: str = ""):
    """Decorator: register a dataset class or factory under ``name``."""

    def deco(fn):
        if name in _DATASETS:
            raise ValueError(f"dataset {name!r} registered twice")
        _DATASETS[name] = fn
        _DOCS[name] = doc or (fn.__doc__ or "").strip().split("\n")[0]
        return fn

    return deco


def _ensure_loaded() -> None:
    # Import the modules that register readers (kept lazy so `import cststereo` stays light).
    import importlib

    for mod in ("cststereo.data.datasets", "cststereo.data.synthetic"):
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as exc:
            if exc.name != mod:
                raise


def list_datasets() -> dict[str, str]:
    """Names of the registered datasets with a one-line description each."""
    _ensure_loaded()
    return dict(sorted(_DOCS.items()))


def build_dataset(name: str, **kwargs):
    """Build the dataset registered as ``name`` (e.g. ``build_dataset("kitti2015", root=...)``).

    ``skip_bad=True`` (any dataset) leaves out the samples that cannot be read, naming each on
    stderr (:class:`cststereo.data.skipbad.SkipBad`)."""
    _ensure_loaded()
    if name not in _DATASETS:
        known = ", ".join(sorted(_DATASETS))
        raise ConfigError(f"unknown dataset {name!r}; known datasets: {known}")
    fn = _DATASETS[name]
    kwargs = dict(kwargs)
    skip_bad = kwargs.pop("skip_bad", False)
    if not isinstance(skip_bad, bool):
        raise ConfigError(f"skip_bad must be true or false, got {skip_bad!r}")
    missing = _check_options(name, fn, kwargs)
    if missing == ["root"]:  # the reader says what its root folder must hold
        kwargs = {**kwargs, "root": None}
    if skip_bad:  # every sample read once; the unreadable ones left out, named and counted
        from cststereo.data.skipbad import SkipBad

        return SkipBad(fn(**kwargs), name)
    return fn(**kwargs)


def dataset_options(name: str) -> list[str]:
    """The keyword options the dataset ``name`` accepts (``--data KEY=VALUE`` and ``--root``)."""
    import inspect

    _ensure_loaded()
    params = inspect.signature(_DATASETS[name]).parameters.values()
    return [p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]


def _check_options(name: str, fn, kwargs: dict) -> list[str]:
    """Unknown or missing options are a one-line ConfigError naming the allowed ones (not a
    TypeError); a missing ``root`` alone is returned for the reader to explain its layout."""
    import inspect

    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):  # pragma: no cover - builtins without a signature
        return []
    params = sig.parameters
    if any(p.kind == p.VAR_KEYWORD for p in params.values()):
        return []
    allowed = [p.name for p in params.values() if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
    usage = getattr(fn, "USAGE", "")
    unknown = [k for k in kwargs if k not in allowed]
    if unknown == ["root"] and usage:
        raise ConfigError(f"dataset {name!r} has no root folder: {usage}")
    if unknown:
        raise ConfigError(f"dataset {name!r} has no option {', '.join(map(repr, unknown))} "
                          f"(given with --data KEY=VALUE or --root); its options: {', '.join(allowed)}"
                          + (f". {usage}" if usage else ""))
    missing = [p.name for p in params.values() if p.default is p.empty and p.name not in kwargs
               and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
    if missing == ["root"]:
        return missing
    if missing:
        raise ConfigError(f"dataset {name!r} needs {', '.join(missing)} (--data KEY=VALUE"
                          + (", or --root for root" if "root" in missing else "") + ")"
                          + (f". {usage}" if usage else ""))
    return []
