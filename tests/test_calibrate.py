"""Class-offset calibration: a hand-worked case, centring, cross-validation by dialogue."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("torch")  # ugotme.export imports torch

from ugotme.export.training.calibrate import cross_validate, fit_class_bias


def test_offset_fixes_an_under_predicted_class():
    gold = [0, 0, 1, 1]
    logits = np.array([[1.0, 0.0], [1.0, 0.0], [1.0, 0.5], [1.0, 0.6]])
    fit = fit_class_bias(logits, gold)
    # before: everything predicted 0 -> F1(0) = 2/3, F1(1) = 0, weighted 33.33
    assert fit.weighted_f1_before == pytest.approx(100 / 3)
    assert fit.weighted_f1_after == pytest.approx(100.0)
    # the first offset that works in |v| order is -0.6 on class 0; centred: (-0.3, +0.3)
    assert fit.bias == pytest.approx([-0.3, 0.3])
    assert (np.argmax(logits + np.array(fit.bias), axis=1) == gold).all()


def test_nothing_to_gain_keeps_zero_offsets():
    logits = np.eye(3) * 2.0
    fit = fit_class_bias(logits, [0, 1, 2])
    assert fit.bias == [0.0, 0.0, 0.0] and fit.weighted_f1_after == fit.weighted_f1_before == 100.0


def test_cross_validation_reports_both_halves():
    rng = np.random.default_rng(0)
    gold = rng.integers(0, 3, 200)
    logits = np.eye(3)[gold] * 1.0 + rng.normal(0, 0.8, (200, 3)) - np.array([0.0, 0.0, 0.9])
    folds = cross_validate(logits, gold, groups=np.arange(200) // 10)
    assert [f["fold"] for f in folds] == [0, 1] and sum(f["held_out"] for f in folds) == 200
    # class 2 is pushed down by a constant: the offsets fitted on one half help the other
    assert all(f["held_out_wf1_after"] > f["held_out_wf1_before"] for f in folds)
    with pytest.raises(ValueError):
        cross_validate(logits, gold, groups=np.zeros(200, int))
    with pytest.raises(ValueError):
        fit_class_bias(logits[:0], gold[:0])
