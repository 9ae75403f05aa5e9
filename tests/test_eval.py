"""ugotme eval through the runtime Engine on a stub bundle (onnx only) over real MELD dialogues:
every utterance answered in dialogue order with its context, F1 and the predictions CSV agree,
the prompt option reaches the engine, dialogues are independent (reset between them)."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

pytest.importorskip("onnx")

from stubs.make_stub_bundle import make_stub_bundle
from ugotme.export.training import meld
from ugotme.export.training.evaluate import EvalOptions, evaluate_bundle
from ugotme.metrics import f1_report
from ugotme.runtime.bundle.manifest import LABELS

MELD_DIR = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "meld"
pytestmark = pytest.mark.skipif(not (MELD_DIR / "dev_sent_emo.csv").is_file(), reason="MELD csv absent")
N_DIALOGUES = 3


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    return make_stub_bundle(tmp_path_factory.mktemp("stub"), padding="dynamic", max_tokens=128)


@pytest.fixture(scope="module")
def training_run(bundle, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval") / "pred.csv"
    return evaluate_bundle(EvalOptions(bundle, MELD_DIR, "dev", predictions=out,
                                       limit_dialogues=N_DIALOGUES)), out


def test_every_utterance_in_order(training_run):
    result, _ = training_run
    dialogues = meld.read_split(MELD_DIR, "dev")[:N_DIALOGUES]
    expected = [(u.dialogue_id, u.utterance_id, u.emotion) for d in dialogues for u in d.utterances]
    assert [(p.dialogue_id, p.utterance_id, p.gold) for p in result.predictions] == expected
    assert result.report.count == len(expected)
    assert result.faces_used == 0 and not any(p.used_faces for p in result.predictions)
    assert all(p.predicted in LABELS for p in result.predictions)
    assert all(abs(sum(p.probabilities) - 1) < 1e-4 for p in result.predictions)


def test_csv_matches_report(training_run):
    result, path = training_run
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0])[:5] == ["dialogue_id", "utterance_id", "predicted", "gold", "used_faces"]
    assert [f"p_{lab}" for lab in LABELS] == list(rows[0])[5:]
    rep = f1_report([LABELS.index(r["gold"]) for r in rows], [LABELS.index(r["predicted"]) for r in rows])
    assert rep.weighted_f1 == pytest.approx(result.report.weighted_f1)
    assert rep.per_class == pytest.approx(result.report.per_class)


def test_prompt_option_changes_the_input(bundle, training_run):
    result, _ = training_run
    deployed = evaluate_bundle(EvalOptions(bundle, MELD_DIR, "dev", prompt="deployment",
                                           limit_dialogues=N_DIALOGUES))
    a = [p.probabilities for p in result.predictions]
    b = [p.probabilities for p in deployed.predictions]
    assert len(a) == len(b) and a != b  # speaker names in the prompt reach the text encoder


def test_dialogues_are_independent(bundle, training_run, tmp_path):
    # The second dialogue alone (a MELD folder holding only it) gives the same answers: the engine
    # was reset between dialogues, and no context leaked from the first.
    result, _ = training_run
    second = meld.read_split(MELD_DIR, "dev")[1].dialogue_id
    with open(MELD_DIR / "dev_sent_emo.csv", newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        rows = [r for r in reader if int(r["Dialogue_ID"]) == second]
        fields = reader.fieldnames
    with open(tmp_path / "dev_sent_emo.csv", "w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    alone = evaluate_bundle(EvalOptions(bundle, tmp_path, "dev"))
    within = [p for p in result.predictions if p.dialogue_id == second]
    assert [p.utterance_id for p in alone.predictions] == [p.utterance_id for p in within]
    for x, y in zip(alone.predictions, within):
        assert x.probabilities == pytest.approx(y.probabilities, abs=1e-6)


def test_cli_prints_paper_table(bundle, tmp_path, capsys):
    from ugotme.cli import main

    rc = main(["eval", "--bundle", str(bundle), "--meld", str(MELD_DIR), "--split", "dev",
               "--limit-dialogues", "1", "--predictions", str(tmp_path / "p.csv"),
               "--json", str(tmp_path / "r.json")])
    assert rc == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[1].split() == ["neutral", "surprise", "fear", "sadness", "joy", "disgust", "anger", "w-F1"]
    assert (tmp_path / "p.csv").is_file() and (tmp_path / "r.json").is_file()
    assert main(["eval", "--bundle", str(tmp_path), "--meld", str(MELD_DIR)]) == 2  # not a bundle
