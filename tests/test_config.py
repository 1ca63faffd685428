"""The config builder: TOML mappings onto frozen dataclasses, overrides, errors that name the field."""

from __future__ import annotations

from dataclasses import FrozenInstanceError, dataclass, field
from typing import Literal

import pytest

from refpts_env.config import ConfigError, build, check_range, override, to_dict
from refpts_env.rng import SeedStreams


@dataclass(frozen=True)
class Inner:
    x: float = 1.0
    mode: Literal["a", "b"] = "a"
    pts: tuple[float, ...] = (1.0, 2.0)

    def __post_init__(self) -> None:
        check_range("inner.x", self.x, 0.0, 2.0)


@dataclass(frozen=True)
class Outer:
    name: str
    inner: Inner = field(default_factory=Inner)
    many: tuple[Inner, ...] = ()
    table: dict[str, Inner] = field(default_factory=dict)
    n: int = 3
    opt: Inner | None = None


def test_build_nested_converts_types() -> None:
    cfg = build(Outer, {"name": "s", "inner": {"x": 2, "pts": [3, 4]}, "many": [{"mode": "b"}], "table": {"k": {}}})
    assert cfg.inner == Inner(2.0, "a", (3.0, 4.0))
    assert isinstance(cfg.inner.x, float)
    assert cfg.many == (Inner(mode="b"),)
    assert cfg.table == {"k": Inner()}
    with pytest.raises(FrozenInstanceError):
        cfg.n = 4  # type: ignore[misc]


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ({"name": "s", "bogus": 1}, r"unknown key Outer\.bogus; allowed keys: name, inner"),
        ({"name": "s", "inner": {"y": 1}}, r"unknown key Outer\.inner\.y"),
        ({"name": "s", "inner": {"x": 5.0}}, r"inner\.x must be in \[0, 2\], got 5\.0"),
        ({"name": "s", "inner": {"x": float("nan")}}, r"inner\.x must be finite"),
        ({"name": "s", "inner": {"mode": "c"}}, r"Outer\.inner\.mode must be one of 'a', 'b'; got 'c'"),
        ({"name": "s", "n": "three"}, r"Outer\.n must be an integer"),
        ({"name": "s", "n": True}, r"Outer\.n must be an integer"),
        ({"name": 3}, r"Outer\.name must be a string"),
        ({"name": "s", "many": {"x": 1}}, r"Outer\.many must be a list"),
        ({}, r"Outer: .*name"),
    ],
)
def test_bad_config_names_the_field(data: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        build(Outer, data)


def test_override_paths_and_deep_merge() -> None:
    cfg = build(Outer, {"name": "s", "inner": {"x": 0.5, "mode": "b"}})
    assert override(cfg, {"inner.x": 1.5}).inner == Inner(1.5, "b")
    assert override(cfg, {"inner__x": 1.5}).inner == Inner(1.5, "b")
    merged = override(cfg, {"inner": {"x": 0.25}})
    assert merged.inner == Inner(0.25, "b"), "a mapping merges into the field, it does not replace it"
    assert override(cfg, {"opt": {"x": 0.1}}).opt == Inner(0.1)
    assert override(cfg, {}) is cfg
    with pytest.raises(ConfigError, match=r"unknown key Outer\.inner\.z"):
        override(cfg, {"inner.z": 1})
    with pytest.raises(ConfigError, match=r"inner\.x must be in"):
        override(cfg, {"inner.x": -1})
    assert to_dict(cfg)["inner"] == {"x": 0.5, "mode": "b", "pts": [1.0, 2.0]}


def test_seed_streams_are_named_independent_and_reproducible() -> None:
    a, b = SeedStreams(7), SeedStreams(7)
    x = a.generator("detector/ego").random(5)
    assert (x == b.generator("detector/ego").random(5)).all()
    assert not (x == a.generator("detector/s1").random(5)).any()
    assert not (x == SeedStreams(8).generator("detector/ego").random(5)).any()
    assert a.int_seed("traffic") == b.int_seed("traffic")
    with pytest.raises(ValueError, match="non-negative integer"):
        SeedStreams(-1)
