"""Every registered planner passes the planner contract (:mod:`tests.planning.contract`)."""

import pytest

from planning.planner import available_planners
from tests.planning.contract import check_mission_within_budget, check_planner_contract

# Small settings where the defaults are slow; the contract does not depend on search effort.
CONTRACT_PLANNERS: dict[str, dict] = {
    "random": {},
    "lawnmower": {},
    "greedy": {"horizon": 3},
    "cmaes": {"generations": 3, "population": 6},
    "mcts": {"simulations": 15},
}


@pytest.mark.parametrize("name", sorted(CONTRACT_PLANNERS))
def test_planner_contract(name: str) -> None:
    check_planner_contract(name, CONTRACT_PLANNERS[name])


@pytest.mark.parametrize("name", sorted(CONTRACT_PLANNERS))
def test_mission_never_exceeds_the_budget_including_planning_time(name: str) -> None:
    check_mission_within_budget(name, CONTRACT_PLANNERS[name])


def test_every_baseline_is_registered_and_found() -> None:
    assert set(CONTRACT_PLANNERS) <= set(available_planners())


def test_baselines_load_without_torch() -> None:
    import subprocess
    import sys

    code = ("import sys\nfrom planning.planner import make_planner\nfrom planning.problem import PlanningProblem\n"
            f"p = PlanningProblem.from_preset('ablation')\nfor n in {sorted(CONTRACT_PLANNERS)!r}: make_planner(n, p)\n"
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "False"
