"""The order units start in: the dearest first, so that the workers of a run finish together."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from dvac.bench.pipeline import evaluate_units, evaluation_units, get_preset, schedule, unit_cost


def _quick_units(tmp_path: Path):
    preset = get_preset("quick")
    return evaluation_units(preset, tmp_path, {(task, 0): tmp_path / task for task in preset.tasks})


def test_schedule_starts_the_oracle_and_the_every_step_methods_first_and_keeps_every_unit(tmp_path):
    units = _quick_units(tmp_path)
    order = schedule(units)
    assert sorted(u.key for u in order) == sorted(u.key for u in units)  # a permutation: nothing lost or added
    methods = [u.method for u in order]
    assert set(methods[:3]) == {"oracle-hindsight-k10"}  # the dearest unit of each case, last in the plan
    assert methods.index("fixed-1") < methods.index("fixed-4") < methods.index("fixed-16")
    assert methods.index("spread-S4-elbow") < methods.index("dvac-alpha2")  # 4 samples per query
    costs = [unit_cost(u) for u in order]
    assert costs == sorted(costs, reverse=True)
    # equal estimates keep the plan's order (the cases in the preset's order)
    fixed1 = [u.task for u in order if u.method == "fixed-1"]
    assert fixed1 == list(get_preset("quick").tasks)


def test_unit_cost_scales_with_the_seeds(tmp_path):
    unit = _quick_units(tmp_path)[0]
    half = dataclasses.replace(unit, seeds=unit.seeds[: len(unit.seeds) // 2])
    assert unit_cost(half) == unit_cost(unit) / 2


class _Recorder:
    """A runner that records the order it is given the units in (and runs nothing)."""

    def __init__(self) -> None:
        self.order: list[str] = []

    def run(self, fn, units):
        for unit in units:
            self.order.append(unit.key)
            yield unit, None


def test_evaluate_units_hands_the_runner_the_schedule(tmp_path):
    units = _quick_units(tmp_path)
    runner = _Recorder()
    evaluate_units(units, runner, progress=False)
    assert runner.order == [u.key for u in schedule(units)]


def test_a_hindsight_oracle_costs_what_its_look_ahead_does(tmp_path):
    """Its first-K seeds, candidates x look-ahead steps and replicates set its cost; a plain method's are untouched."""
    unit = _quick_units(tmp_path)[0]
    assert len(unit.seeds) > 10

    def cost(method: str) -> float:
        return unit_cost(dataclasses.replace(unit, method=method))

    full = cost("oracle-hindsight")
    assert cost("oracle-hindsight-k10") == full * 10 / len(unit.seeds)  # only 10 seeds are evaluated
    assert cost("oracle-hindsight-e4") == 4 * full  # R look-aheads per candidate
    assert cost("oracle-hindsight-h16") == full / 2  # 16 look-ahead steps instead of 32
    assert cost("fixed-4") == len(unit.seeds) * (1.0 + 4.0 / 4)
