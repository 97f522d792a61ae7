"""Config records from mappings: types, bounds, unknown keys, nesting, round trip."""

from dataclasses import dataclass
from typing import Literal

import pytest

from mapping import Grid
from planning.config import ConfigError, check_fields, from_mapping, replace_from_mapping, setting, to_mapping
from planning.problem import PRESETS, ProblemConfig


@dataclass(frozen=True)
class _Inner:
    simulations: int = setting(100, ge=1)
    mode: Literal["fast", "exact"] = "fast"
    scale: float | None = None

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class _Outer:
    mcts: _Inner = _Inner()
    steps_m: tuple[float, float, float] = setting((4.0, 4.0, 3.0), gt=0.0)
    names: tuple[str, ...] = ()


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"mcts": {"simulations": 0}}, "config: planner.mcts.simulations must be ≥ 1, got 0"),
        ({"mcts": {"simulation": 5}}, "config: planner.mcts.simulation is not a known key; accepted: mode, "
                                      "scale, simulations"),
        ({"mcts": {"simulations": True}}, "config: planner.mcts.simulations must be an integer, got True"),
        ({"mcts": {"mode": "slow"}}, "config: planner.mcts.mode must be one of 'fast', 'exact', got 'slow'"),
        ({"mcts": {"scale": "x"}}, "config: planner.mcts.scale must be a number or null, got 'x'"),
        ({"steps_m": [1, 2]}, "config: planner.steps_m must be a list of 3 values, got 2"),
        ({"steps_m": [1, 0, 2]}, "config: planner.steps_m must be > 0, got 0"),
        ({"names": ["a", 3]}, "config: planner.names[1] must be a string, got 3"),
        ({"mcts": 5}, "config: planner.mcts must be a mapping, got 5"),
    ],
)
def test_errors_are_one_line_and_name_the_key(data: dict, message: str) -> None:
    with pytest.raises(ConfigError) as info:
        from_mapping(_Outer, data, path="planner")
    assert str(info.value) == message


def test_values_are_converted_and_defaults_kept() -> None:
    cfg = from_mapping(_Outer, {"mcts": {"simulations": 7.0, "scale": 2}, "steps_m": [1, 2, 3]})
    assert cfg == _Outer(_Inner(7, "fast", 2.0), (1.0, 2.0, 3.0))
    assert isinstance(cfg.mcts.scale, float)


def test_construction_in_code_is_checked_too() -> None:
    with pytest.raises(ConfigError, match="simulations must be ≥ 1, got -3"):
        _Inner(simulations=-3)


def test_problem_config_round_trips_and_merges_partial_nested_mappings() -> None:
    for cfg in PRESETS.values():
        assert from_mapping(ProblemConfig, to_mapping(cfg)) == cfg
    cfg = from_mapping(ProblemConfig, {"grid": {"rows": 10}, "flight": {"measurement_time_s": 1}})
    assert cfg.grid == Grid(10, 15, 2.5) and cfg.flight.measurement_time_s == 1.0
    assert replace_from_mapping(PRESETS["benchmark"], {"budget_s": 90}).budget_s == 90.0


def test_foreign_records_report_their_own_problem_under_the_key() -> None:
    with pytest.raises(ConfigError) as info:
        from_mapping(ProblemConfig, {"camera": {"fov_deg": 200}})
    assert str(info.value).startswith("config: camera is invalid: sensor: fov_deg must be in (0, 180)")
