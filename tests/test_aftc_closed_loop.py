"""AFTC's fault compensation in closed loop, on paired flights of fault15's scenarios.

Margins come from `studies/aftc_compensation.py` (results/chapter5/aftc_compensation.md):
200 paired flights of configs/fault15.yaml (its uncertainty, noise and gyroscopic
disturbance; 15 % loss of rotor 4 at 20 s), 30 s each, post-fault RMSE. Measured paired
differences [mm] (mean, sd, min, max):

    pftc - aftc_oracle          3.55  5.09  -2.91  27.3   (oracle better in 160 of 200)
    aftc_nocomp - aftc_oracle   5.27  4.60  -1.54  27.2   (183 of 200)
    aftc - aftc_oracle          0.50  0.43  -0.54  1.53

Resampling those 200 differences 20,000 times, the mean over 16 flights fell below 0.62 mm
(PFTC), 2.46 mm (no compensation) in 0.1 % of the draws, and the FDD's mean excess over
the oracle never exceeded 1.0 mm. The test flies 16 scenarios the study did not fly
(indices 1000..1015) and asserts, with those margins: the oracle AFTC's mean post-fault
RMSE below PFTC's, the same AFTC without its compensation (``k_max = 0``) worse by over
1 mm, and the FDD-driven AFTC within 1.5 mm of the oracle on average and 2.5 mm in every
flight. A law whose compensation did nothing would fail the second, as would one whose
compensation is applied to the wrong rotor or with the wrong sign.
"""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "studies"))
import aftc_compensation as study  # noqa: E402

INDICES = np.arange(1000, 1016)


@pytest.fixture(scope="module")
def flights():
    return study.fly(INDICES)


def _pf(flights, name):
    out = flights[name]
    assert not np.any(out["crashed"]) and np.all(out["has_fault"]), name
    return 1e3 * out["pf_rmse"].astype(np.float64)


def test_oracle_aftc_beats_pftc_after_the_fault(flights):
    d = _pf(flights, "pftc") - _pf(flights, "aftc_oracle")
    assert d.mean() > 0.0, d


def test_switching_the_compensation_off_costs_over_a_millimetre(flights):
    """Same controller, same switch and gains; only K = 0 in the allocation."""
    d = _pf(flights, "aftc_nocomp") - _pf(flights, "aftc_oracle")
    assert d.mean() > 1.0, d


def test_fdd_driven_aftc_is_within_a_stated_margin_of_the_oracle(flights):
    d = _pf(flights, "aftc") - _pf(flights, "aftc_oracle")
    assert d.mean() < 1.5 and d.max() < 2.5, d
    c = flights["aftc"]["ctrl"]
    assert np.all(c["fdd_rotor"] == 4) and not np.any(c["fdd_false_alarm"])
