"""The generic settings validator (wormcore.settings) on a small synthetic section."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from wormcore.errors import ConfigError
from wormcore.settings import (
    KeyPathError,
    Section,
    as_plain,
    known_keys,
    load_dataclass,
    located,
    read_yaml_file,
    spec,
)


@dataclass(frozen=True)
class Pump(Section):
    rate_hz: float = field(default=2.0, metadata=spec("strokes per second", low=0.0, low_open=True))
    mode: Literal["on", "off"] = field(default="on", metadata=spec("what it does"))
    gains: tuple[float, ...] = field(default=(1.0,), metadata=spec("per stage"))
    limits: dict[int, float] = field(default_factory=dict, metadata=spec("per channel"))
    mode_bits: int = field(default=0o640, metadata=spec("a mode", low=0, high=0o777, octal=True))

    def _check(self) -> None:
        if len(self.gains) > 3:
            raise KeyPathError(("gains",), f"at most 3 stages, got {len(self.gains)}")


@dataclass(frozen=True)
class Plant(Section):
    pump: Pump = field(default_factory=Pump, metadata=spec("the pump"))
    name: str | None = field(default=None, metadata=spec("a name", nonempty=True))


def error_of(data: object) -> str:
    with pytest.raises(KeyPathError) as caught:
        load_dataclass(Plant, data)
    return caught.value.render()


def test_a_section_loads_with_its_defaults_and_round_trips() -> None:
    assert load_dataclass(Plant, None) == Plant()
    plant = load_dataclass(
        Plant, {"pump": {"rate_hz": 3, "limits": {"2": 1.5}, "mode_bits": "0600"}, "name": "p"}
    )
    assert plant.pump.rate_hz == 3.0 and isinstance(plant.pump.rate_hz, float)
    assert plant.pump.limits == {2: 1.5} and plant.pump.mode_bits == 0o600
    assert as_plain(plant)["pump"]["mode_bits"] == "0600"
    assert load_dataclass(Plant, as_plain(plant)) == plant
    assert known_keys(Plant) == (
        "pump.rate_hz",
        "pump.mode",
        "pump.gains",
        "pump.limits",
        "pump.mode_bits",
        "name",
    )


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (
            {"pump": {"rate_hz": 0}},
            "config key pump.rate_hz: expected a positive number of Hz, got 0",
        ),
        ({"pump": {"rate_hz": True}}, "config key pump.rate_hz: expected a positive number of Hz"),
        (
            {"pump": {"mode": "ON"}},
            "config key pump.mode: expected one of 'on', 'off', got 'ON' (did you mean 'on'?)",
        ),
        ({"pump": {"gains": [1, "x"]}}, "config key pump.gains[1]: expected a number, got 'x'"),
        ({"pump": {"gains": [1, 2, 3, 4]}}, "config key pump.gains: at most 3 stages, got 4"),
        ({"pump": {"limits": {"a": 1}}}, "config key pump.limits.a: expected an integer key"),
        ({"pump": {"rte_hz": 1}}, "unknown key pump.rte_hz (did you mean pump.rate_hz?)"),
        ({"rate_hz": 1}, "unknown key rate_hz (did you mean pump.rate_hz?)"),
        ({"zzz": 1}, "unknown key zzz (known keys: pump, name)"),
        ({"pump": 5}, "config key pump: expected a mapping with keys such as rate_hz, mode"),
        ({"name": ""}, "config key name: expected a non-empty string, got ''"),
    ],
)
def test_errors_name_the_key_path(data: object, message: str) -> None:
    assert error_of(data).startswith(message)


def test_errors_in_a_file_name_the_file_and_line(tmp_path: Path) -> None:
    path = tmp_path / "plant.yaml"
    path.write_text("name: p\npump:\n  mode: 'on'\n  rate_hz: -1\n", encoding="utf-8")
    data, text = read_yaml_file(path)
    with pytest.raises(KeyPathError) as caught:
        load_dataclass(Plant, data)
    error = located(caught.value, str(path), text)
    assert (
        str(error)
        == f"{path}:4: config key pump.rate_hz: expected a positive number of Hz, got -1.0"
    )
    path.write_text("pump:\n  mode: 'on'\n  mode: 'off'\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"plant\.yaml:3:3: invalid YAML: found duplicate key"):
        read_yaml_file(path)
    path.write_text("pump:\n  rate_hz: 1e-4\n", encoding="utf-8")
    data, _ = read_yaml_file(path)
    assert load_dataclass(Plant, data).pump.rate_hz == 1e-4
