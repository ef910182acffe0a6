"""CommonRoad's official solution checker on solutions: each check of `valid_solution` on its own (the
library raises on the first failure), the feasibility of the trajectory for its vehicle model, and the
cost under the solution's cost function. Prints one JSON line per pair, in order; a pair the library
cannot read at all gets {"error": ...}. `lap commonroad --all DIR --checker PYTHON` runs it (it is built
into the `lap` binary); it needs PyPI's commonroad-drivability-checker.

    python commonroad_check.py SCENARIO.xml SOLUTION.xml [SCENARIO.xml SOLUTION.xml ...]
"""

import json
import sys

from commonroad.common.file_reader import CommonRoadFileReader
from commonroad.common.solution import CommonRoadSolutionReader
from commonroad_dc.costs.evaluation import CostFunctionEvaluator
from commonroad_dc.feasibility import solution_checker as sc


def check(fn, *args):
    """True when the check passes, else the checker's message."""
    try:
        result = fn(*args)
        return True if result is None else bool(result)
    except Exception as e:  # the checker signals every failure by raising
        return f"{type(e).__name__}: {e}"


def verdict(scenario_path, solution_path):
    scenario, problems = CommonRoadFileReader(scenario_path).open()
    solution = CommonRoadSolutionReader.open(solution_path)
    checks = {
        "solved_all_problems": check(sc.solved_all_problems, problems, solution),
        "goal_reached": check(sc.goal_reached, scenario, problems, solution),
        "starts_at_correct_state": check(sc.starts_at_correct_state, solution, problems),
        "no_obstacle_collision": check(lambda *a: not sc.obstacle_collision(*a), scenario, problems, solution),
        "no_boundary_collision": check(lambda *a: not sc.boundary_collision(*a), scenario, problems, solution),
        "feasible": check(
            lambda: all(r[0] for r in sc.solution_feasible(solution, scenario.dt, problems).values())
        ),
    }
    valid = check(lambda: sc.valid_solution(scenario, problems, solution)[0])
    try:
        result = CostFunctionEvaluator.init_from_solution(solution).evaluate_solution(scenario, problems, solution)
        cost = result.total_costs
    except Exception as e:
        cost = f"{type(e).__name__}: {e}"
    return {"benchmark_id": solution.benchmark_id, "valid": valid is True, "checks": checks,
            "valid_solution": valid, "cost": cost}


def main():
    args = sys.argv[1:]
    if not args or len(args) % 2:
        sys.exit("usage: commonroad_check.py SCENARIO.xml SOLUTION.xml [SCENARIO.xml SOLUTION.xml ...]")
    # One line per pair on stdout, whatever the libraries print: theirs goes to stderr.
    verdicts, sys.stdout = sys.stdout, sys.stderr
    for scenario_path, solution_path in zip(args[::2], args[1::2]):
        try:
            line = verdict(scenario_path, solution_path)
        except Exception as e:
            line = {"error": f"{type(e).__name__}: {e}"}
        print(json.dumps(line), file=verdicts, flush=True)


if __name__ == "__main__":
    main()
