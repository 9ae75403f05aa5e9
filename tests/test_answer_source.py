"""What the answers come from (server/answer_source.py): an untrained component makes the answers
not meaningful only where it answers."""

from __future__ import annotations

from types import SimpleNamespace

from ugotme.server.answer_source import answer_source, engine_answer_source


def test_an_unused_untrained_face_encoder_is_said_to_be_unused() -> None:
    source = answer_source(["face_encoder"], faces=False, weights="ugotme train on MELD transcripts (text only)")
    assert source.meaningful and source.untrained_unused == ("face_encoder",)
    sentence = source.sentence()
    assert sentence is not None and "NOT meaningful" not in sentence
    assert "not used for the answers: face_encoder" in sentence and "text alone" in sentence
    assert "MELD transcripts" in sentence


def test_an_untrained_component_that_answers_makes_the_answers_not_meaningful() -> None:
    for untrained, faces in ((["fusion"], False), (["face_encoder"], True), (["mtcnn_pnet", "face_encoder"], True)):
        source = answer_source(untrained, faces=faces)
        assert not source.meaningful and "NOT meaningful" in (source.sentence() or ""), untrained
    mixed = answer_source(["face_encoder", "text_encoder"], faces=False)
    assert mixed.untrained_used == ("text_encoder",) and mixed.untrained_unused == ("face_encoder",)
    assert "not used for the answers: face_encoder" in (mixed.sentence() or "")
    assert answer_source([], faces=True).sentence() is None


def test_the_engine_says_whether_faces_answer_by_what_it_loaded() -> None:
    manifest = SimpleNamespace(graphs={"fusion": SimpleNamespace(trained=True, weights_source="MELD head")})
    text_only = SimpleNamespace(untrained_components=["face_encoder"], manifest=manifest,
                                loaded_graphs=["mtcnn_pnet", "mtcnn_rnet", "mtcnn_onet", "text_encoder", "fusion"])
    source = engine_answer_source(text_only)
    assert source.meaningful and not source.faces and source.weights == "MELD head"
    with_faces = SimpleNamespace(untrained_components=["face_encoder"], manifest=manifest,
                                 loaded_graphs=["face_encoder", "text_encoder", "fusion"])
    assert not engine_answer_source(with_faces).meaningful
    untrained_fusion = SimpleNamespace(untrained_components=["fusion"], manifest=None,
                                       loaded_graphs=["text_encoder", "fusion"])
    assert not engine_answer_source(untrained_fusion).meaningful
