"""Fig. 5's points: accuracy against the dictionary size, from a sweep result or its JSON file."""

from __future__ import annotations

import json
import math

import pytest

from dlsr_torch.errors import ConfigError
from dlsr_torch.io import strict_json
from dlsr_torch.viz import sweep_points


def test_sweep_points_sorted_in_percent_and_nan_survives_the_json_file():
    result = {"points": [{"n_components": 16, "accuracy_mean": 0.8, "accuracy_std": 0.01},
                         {"n_components": 8, "accuracy_mean": float("nan"), "accuracy_std": float("nan")}]}
    d, mean, std = sweep_points(result)
    assert d == [8, 16] and mean[1] == pytest.approx(80.0) and std[1] == pytest.approx(1.0)
    assert math.isnan(mean[0]) and math.isnan(std[0])
    # the file strict_json writes has null there; it reads back as the same points
    d2, mean2, std2 = sweep_points(json.loads(strict_json(result)))
    assert d2 == d and mean2[1] == mean[1] and math.isnan(mean2[0]) and math.isnan(std2[0])


@pytest.mark.parametrize("bad", [{}, {"points": []}, [1, 2], {"points": [{"n_components": 8, "accuracy_mean": 0.5}]},
                                 {"points": [{"n_components": 8, "accuracy_mean": "high", "accuracy_std": 0.1}]}])
def test_sweep_points_refuses_results_without_points(bad):
    with pytest.raises(ConfigError):
        sweep_points(bad)
