"""Weighted and per-class F1 against hand-worked examples (and sklearn where installed)."""

import numpy as np
import pytest

from ugotme.metrics import confusion_matrix, f1_report, format_table, PAPER_ORDER
from ugotme.runtime.bundle.manifest import LABELS


def test_hand_worked_three_classes():
    # gold: a a a b b c ; pred: a a b b c c
    # a: tp 2, pred 2, support 3 -> F1 = 4/5 = 0.8
    # b: tp 1, pred 2, support 2 -> F1 = 2/4 = 0.5
    # c: tp 1, pred 2, support 1 -> F1 = 2/3
    # weighted = (3*0.8 + 2*0.5 + 1*2/3) / 6 = 0.6777...
    rep = f1_report([0, 0, 0, 1, 1, 2], [0, 0, 1, 1, 2, 2], labels=("a", "b", "c"))
    assert rep.per_class["a"] == pytest.approx(80.0)
    assert rep.per_class["b"] == pytest.approx(50.0)
    assert rep.per_class["c"] == pytest.approx(200.0 / 3)
    assert rep.weighted_f1 == pytest.approx(100 * (2.4 + 1.0 + 2 / 3) / 6)
    assert rep.accuracy == pytest.approx(400 / 6)
    assert rep.support == {"a": 3, "b": 2, "c": 1}


def test_absent_classes_score_zero_and_weigh_nothing():
    # Only neutral (0) and joy (4) in gold; a wrong 'fear' prediction costs neutral recall.
    gold = [0, 0, 4, 4]
    pred = [0, 2, 4, 4]
    rep = f1_report(gold, pred)
    assert rep.per_class["fear"] == 0.0
    assert rep.per_class["surprise"] == 0.0
    assert rep.per_class["neutral"] == pytest.approx(100 * 2 / 3)  # tp 1, pred 1, support 2
    assert rep.per_class["joy"] == pytest.approx(100.0)
    assert rep.weighted_f1 == pytest.approx(100 * (2 * 2 / 3 + 2 * 1.0) / 4)


def test_perfect_and_all_wrong():
    y = [0, 1, 2, 3, 4, 5, 6, 6]
    assert f1_report(y, y).weighted_f1 == pytest.approx(100.0)
    assert f1_report([0, 0], [1, 1]).weighted_f1 == 0.0


def test_confusion_and_errors():
    cm = confusion_matrix(np.array([0, 1, 1]), np.array([1, 1, 0]), 2)
    assert cm.tolist() == [[0, 1], [1, 1]]
    with pytest.raises(ValueError):
        confusion_matrix(np.array([0, 1]), np.array([0]), 2)
    with pytest.raises(ValueError):
        confusion_matrix(np.array([0, 7]), np.array([0, 1]), 7)
    with pytest.raises(ValueError):
        f1_report([], [])


def test_against_sklearn():
    sklearn_metrics = pytest.importorskip("sklearn.metrics")
    rng = np.random.default_rng(0)
    gold = rng.integers(0, 7, 500)
    pred = np.where(rng.random(500) < 0.6, gold, rng.integers(0, 6, 500))
    rep = f1_report(gold, pred)
    ref = sklearn_metrics.f1_score(gold, pred, average="weighted", labels=list(range(7)))
    per = sklearn_metrics.f1_score(gold, pred, average=None, labels=list(range(7)))
    assert rep.weighted_f1 == pytest.approx(100 * ref)
    assert [rep.per_class[n] for n in LABELS] == pytest.approx(list(100 * per))


def test_table_layout_is_paper_order():
    rep = f1_report([0, 1, 2, 3, 4, 5, 6], [0, 1, 2, 3, 4, 5, 0])
    lines = format_table(rep, "test").splitlines()
    assert lines[0] == "test"
    assert lines[1].split() == list(PAPER_ORDER) + ["w-F1"]
    assert PAPER_ORDER == ("neutral", "surprise", "fear", "sadness", "joy", "disgust", "anger")
    figures = [float(v) for v in lines[2].split()]
    assert figures[-1] == pytest.approx(rep.weighted_f1, abs=0.005)
    assert figures[6] == 0.0  # anger never predicted right
