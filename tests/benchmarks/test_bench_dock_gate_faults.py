"""benchmarks/dock_gate_faults.py: the sweep's rows (one short noisy trial each way) and its input checks."""

import pytest


def test_a_row_counts_each_outcome_of_the_trials_run(benchmark_module):
    sweep = benchmark_module("dock_gate_faults")
    for on in (False, True):
        s = sweep.run_case("hub_scale:0.97", "rays_after_hub_contradiction", on, trials=2, seed=2024)
        cells = [c.strip() for c in sweep.row("hub_scale:0.97", on, s).split("|")[1:-1]]
        assert cells[:2] == ["`hub_scale:0.97`", "on" if on else "off"]
        assert sum(int(n) for n in cells[2].split(" / ")) == 2, cells
        assert sweep.HEADER.splitlines()[1].count("|") == len(cells) + 1


def test_bad_faults_or_rules_are_one_line(benchmark_module):
    sweep = benchmark_module("dock_gate_faults")
    assert sweep.parse_args("phantom:3@3.0, hub_scale:1.1", "target_switch") == ["phantom:3@3.0", "hub_scale:1.1"]
    for faults, rule in (("", "target_switch"), ("nosuch:1", "target_switch"), ("hub_scale:x", "target_switch"),
                         ("hub_scale:1.1", "max_retries"), ("hub_scale:1.1", "nosuch")):
        with pytest.raises(SystemExit, match="error: --(faults|rule)"):
            sweep.parse_args(faults, rule)
