from dataclasses import dataclass, field

import pytest

from cststereo.config import from_dict, parse_overrides, replace, to_dict
from cststereo.errors import ConfigError


@dataclass(frozen=True)
class Inner:
    crop: tuple[int, int] = (10, 20)
    p: float = 0.5


@dataclass(frozen=True)
class Outer:
    name: str = "a"
    steps: int = 3
    inner: Inner = Inner()
    scales: tuple[float, ...] = (1.5, 1.0)
    maybe: int | None = None
    extra: dict = field(default_factory=dict)


def test_from_dict_builds_nested_and_coerces():
    cfg = from_dict(Outer, {"steps": "7", "inner": {"crop": [3, 4]}, "scales": "2,1,0.5", "maybe": 5})
    assert cfg.steps == 7 and cfg.inner.crop == (3, 4) and cfg.scales == (2.0, 1.0, 0.5) and cfg.maybe == 5
    assert from_dict(Outer, to_dict(cfg)) == cfg


def test_unknown_key_lists_allowed():
    with pytest.raises(ConfigError, match=r"unknown config key\(s\) stepz.*allowed: .*steps"):
        from_dict(Outer, {"stepz": 1})
    with pytest.raises(ConfigError, match="inner.q"):
        from_dict(Outer, {"inner": {"q": 1}})


def test_bad_types_are_errors():
    with pytest.raises(ConfigError, match="steps"):
        from_dict(Outer, {"steps": "many"})
    with pytest.raises(ConfigError, match="integer"):
        from_dict(Outer, {"steps": 2.5})
    with pytest.raises(ConfigError, match="2 values"):
        from_dict(Outer, {"inner": {"crop": [1, 2, 3]}})


def test_replace_with_dotted_keys():
    cfg = replace(Outer(), {"inner.p": 0.25, "steps": 9})
    assert cfg.inner.p == 0.25 and cfg.steps == 9 and cfg.inner.crop == (10, 20)
    with pytest.raises(ConfigError, match="unknown config key 'inner.z'"):
        replace(Outer(), {"inner.z": 1})
    # below a free-form mapping field new entries are allowed (model_kwargs.max_disp=192)
    cfg = replace(Outer(extra={"a": 1}), {"extra.b": 2, "extra.a": 3})
    assert cfg.extra == {"a": 3, "b": 2} and cfg.inner == Inner()
    with pytest.raises(ConfigError, match="unknown config key 'maybe.z'"):
        replace(Outer(), {"maybe.z": 1})


def test_dotted_model_kwargs_on_the_training_config():
    from cststereo.engine.supervised import get_preset

    cfg = replace(get_preset("tiny-synth-selective"), {"model_kwargs.max_disp": 192})
    assert cfg.model_kwargs == {"max_disp": 192}
    with pytest.raises(ConfigError, match="unknown config key 'augment.cropz'"):
        replace(cfg, {"augment.cropz": [1, 2]})


def test_parse_overrides_json_values():
    assert parse_overrides(["a=1", "b=[1,2]", "c=text", "d=true"]) == {"a": 1, "b": [1, 2], "c": "text", "d": True}
    with pytest.raises(ConfigError):
        parse_overrides(["novalue"])
