"""``InsertionGate.axis`` on its own (stub estimates): which limit holds for which kind of axes."""

from types import SimpleNamespace

import numpy as np
import pytest

from colibri_dock.config import GateConfig
from colibri_dock.planning.gate import InsertionGate

TRUTH = np.array([0.0, 0.0, 1.0])


def _tilted(deg: float) -> np.ndarray:
    return np.array([np.sin(np.radians(deg)), 0.0, np.cos(np.radians(deg))])


def _estimates(turn_deg: float, view_deg: float, from_fit: bool):
    """12 axes on the truth (the window's mean), their views' spread: ``turn_deg`` between views ``view_deg`` apart."""
    views = SimpleNamespace(spread=lambda: (np.radians(view_deg), np.radians(turn_deg)))
    return SimpleNamespace(checked_axes=lambda: np.stack([TRUTH] * 12), axis_base=TRUTH, axis_from_fit=from_fit,
                           checked_views=lambda: views)


@pytest.mark.parametrize("fits_trocar, min_fit_axes, from_fit, turn_deg, fails", [
    (True, 2, False, 8.0, False),    # the network's axes, the fit required: the wider limit (10 deg)
    (True, 2, False, 12.0, True),    # ... beyond it
    (True, 2, True, 8.0, True),      # the fit's axes in use: 6 deg
    (False, 2, False, 8.0, True),    # a perception without the fit: the network's axes are inserted on, 6 deg
    (True, 0, False, 8.0, True),     # the fit check off: likewise
])
def test_the_networks_axes_get_the_wider_limit_only_where_the_fits_are_required(fits_trocar, min_fit_axes, from_fit,
                                                                              turn_deg, fails):
    cfg = GateConfig(max_axis_spread_rad=np.radians(6.0), max_net_axis_spread_rad=np.radians(10.0),
                     min_fit_axes=min_fit_axes)
    values: dict = {}
    why = InsertionGate(cfg, fits_trocar=fits_trocar).axis(_estimates(turn_deg, 9.0, from_fit), values)
    assert (why is not None) == fails, why
    if fails:
        assert "turns with the view" in why and f"{turn_deg:.1f} deg" in why
    assert np.isclose(values["axis_change_rad"], np.radians(turn_deg))


def test_the_wider_limit_is_never_below_the_general_one():
    cfg = GateConfig(max_axis_spread_rad=np.radians(6.0), max_net_axis_spread_rad=np.radians(3.0), min_fit_axes=2)
    assert InsertionGate(cfg, fits_trocar=True).axis(_estimates(5.0, 9.0, False), {}) is None
    assert InsertionGate(cfg, fits_trocar=True).axis(_estimates(7.0, 9.0, False), {}) is not None


def _fitted(errors_deg: list[float], mean_deg: float):
    """Fitted axes in use (``errors_deg`` off the truth, in one plane) and their mean ``mean_deg`` off it."""
    return SimpleNamespace(checked_axes=lambda: np.stack([_tilted(e) for e in errors_deg]), axis_base=_tilted(mean_deg),
                           axis_from_fit=True, fitted_axes=lambda: len(errors_deg))


@pytest.mark.parametrize("errors_deg, mean_deg, limit_deg, fails", [
    ([15.1, 14.8, 13.3, 13.6, 1.6], 14.0, 6.0, True),   # render 2031/10: four fits wrong alike outvote the right one
    ([15.1, 14.8, 13.3, 13.6, 1.6], 14.0, 0.0, False),  # the check off: the mean's majority went in 14 deg off
    ([1.0, 2.5, -1.5, 0.5, 3.0], 1.0, 6.0, False),      # fits that agree
    ([14.0] * 8 + [1.6], 14.0, 6.0, True),              # 9 fits: still fewer than the median check needs
    ([14.0] * 9 + [1.6], 14.0, 6.0, False),             # 10: the axis check's median (and its turn check) decide
])
def test_a_few_fitted_axes_each_agree_with_their_mean(errors_deg, mean_deg, limit_deg, fails):
    cfg = GateConfig(min_fit_axes=2, max_few_fit_dev_rad=np.radians(limit_deg))
    values: dict = {}
    why = InsertionGate(cfg, fits_trocar=True).fit(_fitted(errors_deg, mean_deg), values)
    assert (why is not None) == fails, why
    if fails:
        assert "axes disagree" in why and "12.4 deg" in why
    assert values["fit_axes"] == len(errors_deg)
