"""Expression policy: default Ameca table, user tables, seeded variant choice."""

from __future__ import annotations

import json

import pytest

from ugotme.runtime.errors import ManifestError
from ugotme.runtime.bundle.manifest import LABELS
from ugotme.runtime.turn.policy import DEFAULT_EXPRESSIONS, ExpressionPolicy


def test_default_table_is_the_reference_animations():
    assert set(DEFAULT_EXPRESSIONS) == set(LABELS)
    assert DEFAULT_EXPRESSIONS["neutral"] == ("Chat Expressions.dir/Chat_G2_Neutral.project",)
    assert DEFAULT_EXPRESSIONS["joy"] == ("Chat Expressions.dir/Chat_G2_Happy_1.project",
                                          "Chat Expressions.dir/Chat_G2_Happy_2.project")
    assert DEFAULT_EXPRESSIONS["anger"][2] == "Chat Expressions.dir/Chat_G2_Angry_3.project"
    counts = {k: len(v) for k, v in DEFAULT_EXPRESSIONS.items()}
    assert counts == {"neutral": 1, "surprise": 2, "fear": 2, "sadness": 2, "joy": 2, "disgust": 2,
                      "anger": 3}
    assert DEFAULT_EXPRESSIONS["disgust"][0].endswith("Chat_G2_Dislike_1.project")
    assert DEFAULT_EXPRESSIONS["surprise"][1].endswith("Chat_G2_Surprised_2.project")


def test_seeded_choice_is_deterministic_and_covers_variants():
    a, b = ExpressionPolicy(seed=3), ExpressionPolicy(seed=3)
    seq_a = [a.choose("anger") for _ in range(50)]
    assert seq_a == [b.choose("anger") for _ in range(50)]
    assert set(seq_a) == set(DEFAULT_EXPRESSIONS["anger"])
    a.reset()
    assert [a.choose("anger") for _ in range(50)] == seq_a
    assert ExpressionPolicy(seed=4).choose("neutral") == DEFAULT_EXPRESSIONS["neutral"][0]
    with pytest.raises(ManifestError):
        a.choose("boredom")


def test_user_table_from_json(tmp_path):
    table = {lab: [f"{lab}_a", f"{lab}_b"] for lab in LABELS}
    path = tmp_path / "table.json"
    path.write_text(json.dumps(table))
    pol = ExpressionPolicy.from_file(path, seed=0)
    assert pol.choose("joy") in ("joy_a", "joy_b")


@pytest.mark.parametrize("mutate,match", [
    (lambda t: t.pop("fear"), "missing labels \\['fear'\\]"),
    (lambda t: t.update(boredom=["x"]), "unknown labels \\['boredom'\\]"),
    (lambda t: t.update(joy=[]), "non-empty"),
    (lambda t: t.update(joy="Happy"), "non-empty"),
    (lambda t: t.update(joy=[""]), "invalid names"),
])
def test_bad_tables_are_refused(tmp_path, mutate, match):
    table = {lab: [lab] for lab in LABELS}
    mutate(table)
    path = tmp_path / "table.json"
    path.write_text(json.dumps(table))
    with pytest.raises(ManifestError, match=match):
        ExpressionPolicy.from_file(path)


def test_unreadable_table(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text("{not json")
    with pytest.raises(ManifestError, match="JSON"):
        ExpressionPolicy.from_file(path)
    with pytest.raises(ManifestError, match="cannot read"):
        ExpressionPolicy.from_file(tmp_path / "absent.json")
