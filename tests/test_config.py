"""The strict config loader: unknown keys and wrong types name the key."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Optional

import pytest

from pbt.base.config import (
    ConfigError,
    check,
    config_diff,
    describe,
    from_dict,
    load_config,
    to_dict,
)


@dataclass
class Inner:
    lr: float = 1e-3
    """Learning rate."""
    layers: int = 2
    """Number of layers."""

    def __post_init__(self):
        check(self.layers >= 1, "layers", f"must be >= 1, got {self.layers}")


@dataclass
class Outer:
    name: str = "x"
    """Run name."""
    mode: Literal["a", "b"] = "a"
    """Which mode."""
    flag: bool = False
    """A switch."""
    maybe: Optional[int] = None
    """Optional count."""
    rows: list[list[float]] = field(default_factory=lambda: [[1.0]])
    """A matrix."""
    inner: Inner = field(default_factory=Inner)
    """Nested component."""


def test_roundtrip_and_defaults():
    cfg = from_dict(Outer, {"inner": {"lr": 2}, "rows": [[1, 2], [3, 4]], "maybe": 3})
    assert cfg.inner.lr == 2.0 and isinstance(cfg.inner.lr, float)
    assert cfg.rows == [[1.0, 2.0], [3.0, 4.0]]
    assert from_dict(Outer, to_dict(cfg)) == cfg


@pytest.mark.parametrize("data, key, words", [
    ({"nmae": "y"}, "nmae", "unknown key"),
    ({"inner": {"lrr": 1}}, "inner.lrr", "unknown key"),
    ({"inner": {"layers": "two"}}, "inner.layers", "expected int"),
    ({"inner": {"layers": 1.5}}, "inner.layers", "expected int"),
    ({"flag": 1}, "flag", "expected bool"),
    ({"inner": {"layers": True}}, "inner.layers", "expected int"),
    ({"mode": "c"}, "mode", "one of"),
    ({"rows": [[1, "x"]]}, "rows[0][1]", "expected float"),
    ({"inner": {"layers": 0}}, "inner.layers", "must be >= 1"),
    ({"inner": 3}, "inner", "expected a mapping"),
])
def test_errors_name_the_key(data, key, words):
    with pytest.raises(ConfigError) as info:
        from_dict(Outer, data)
    assert info.value.key == key
    assert words in str(info.value)
    assert str(info.value).startswith(key)


def test_yaml_and_overrides(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("name: run\ninner:\n  lr: 1e-4\n")
    cfg = load_config(Outer, path, overrides=["inner.layers=3", "flag=true"])
    assert cfg.inner.lr == 1e-4 and cfg.inner.layers == 3 and cfg.flag is True
    with pytest.raises(ConfigError, match="inner.bad"):
        load_config(Outer, path, overrides=["inner.bad=1"])
    with pytest.raises(ConfigError, match="not found"):
        load_config(Outer, tmp_path / "missing.yaml")


def test_diff_and_describe():
    a = to_dict(Outer())
    b = to_dict(from_dict(Outer, {"inner": {"lr": 0.5}, "name": "z"}))
    assert config_diff(a, b) == ["inner.lr", "name"]
    text = describe(Outer)
    assert "inner.lr: float = 0.001  -- Learning rate." in text
    assert "mode: one of 'a', 'b'" in text
