"""The error check's threshold rules (viscera.rom.error_calibration) on synthetic readings: the
smaller of the scale-corrected ratio rule and the no-miss rule, so every calibration record whose
true error is above the target is flagged."""

from __future__ import annotations

import numpy as np
import pytest

from viscera.rom.error_calibration import calibrate_threshold, default_target


def test_the_target_is_the_loops_default_threshold():
    assert default_target() == pytest.approx(0.05)


def test_an_estimate_twice_the_truth_doubles_the_threshold():
    truth = np.array([0.01, 0.02, 0.04, 0.08, 0.16])
    c = calibrate_threshold(2.0 * truth, truth)
    # no-miss: the smallest estimate above 5 % true error is 0.16; ratio rule 0.05 x 2 = 0.1
    assert c["rule"] == "ratio" and c["threshold"] == pytest.approx(0.1)
    assert c["threshold_no_miss_rule"] == pytest.approx(0.16) and c["threshold_no_miss_rule"] < 0.16
    assert c["ratio_median"] == pytest.approx(2.0)
    assert c["n_above_target"] == c["flagged_above_target"] == 2 and c["flagged_below_target"] == 0
    assert c["spearman"] == pytest.approx(1.0)


def test_a_record_the_ratio_rule_would_miss_lowers_the_threshold():
    # one record at 9 % true error estimated at only 3 %: the ratio rule (0.05) would miss it
    truth = np.array([0.01, 0.02, 0.03, 0.09, 0.2])
    est = np.array([0.01, 0.02, 0.03, 0.03, 0.2])
    c = calibrate_threshold(est, truth)
    assert c["rule"] == "no-miss" and c["threshold"] == pytest.approx(0.03) and c["threshold"] < 0.03
    assert c["flagged_above_target"] == c["n_above_target"] == 2
    assert c["flagged_below_target"] == 1  # the 3 % record: a false alarm, the price of no miss


def test_no_record_above_the_target_leaves_the_ratio_rule():
    truth = np.array([0.005, 0.01, 0.02])
    c = calibrate_threshold(truth / 2, truth, target=0.05)
    assert c["rule"] == "ratio" and c["threshold"] == pytest.approx(0.025)
    assert c["threshold_no_miss_rule"] is None and c["n_above_target"] == 0


def test_a_failed_check_counts_as_an_alarm_and_a_zero_estimate_flags_everything():
    truth = np.array([0.01, 0.1, 0.2])
    c = calibrate_threshold(np.array([0.01, np.inf, 0.3]), truth)
    assert c["flagged_above_target"] == 2  # the inf estimate is flagged
    c = calibrate_threshold(np.array([0.01, 0.0, 0.3]), truth)
    # no threshold flags an estimate of exactly 0: reported as the one missed record
    assert c["rule"] == "flag-all" and 0 < c["threshold"] < 1e-300 and c["flagged_above_target"] == 1


def test_bad_inputs_name_the_problem():
    with pytest.raises(ValueError, match="as many estimates"):
        calibrate_threshold(np.array([0.1]), np.array([0.1, 0.2]))
    with pytest.raises(ValueError, match="target"):
        calibrate_threshold(np.array([0.1]), np.array([0.1]), target=-1.0)
