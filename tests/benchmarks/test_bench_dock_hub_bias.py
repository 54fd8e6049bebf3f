"""benchmarks/dock_hub_bias.py: the sweep's rows (one short noisy trial each way) and its input check."""

import pytest


def test_a_row_counts_each_outcome_of_the_trials_run(benchmark_module):
    bias = benchmark_module("dock_hub_bias")
    for rays_after in (False, True):
        s = bias.run_case(0.97, rays_after, trials=2, seed=2024)
        cells = [c.strip() for c in bias.row(0.97, rays_after, s).split("|")[1:-1]]
        assert cells[:2] == ["0.97", "on" if rays_after else "off"]
        assert sum(int(n) for n in cells[2].split(" / ")) == 2, cells
        assert bias.HEADER.splitlines()[1].count("|") == len(cells) + 1


def test_bad_scales_are_one_line(benchmark_module):
    bias = benchmark_module("dock_hub_bias")
    assert bias.parse_scales("0.9,1.1") == [0.9, 1.1]
    for bad in ("", "a,1", "0.9,-1", "0"):
        with pytest.raises(SystemExit, match="error: --scales"):
            bias.parse_scales(bad)
