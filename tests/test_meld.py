"""The MELD csv reader on the real files (skipped when ../shared/data/meld is absent)."""

from pathlib import Path

import pytest

from ugotme.export.training import meld

MELD_DIR = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "meld"
needs_meld = pytest.mark.skipif(not (MELD_DIR / "dev_sent_emo.csv").is_file(), reason="MELD csv absent")


@needs_meld
@pytest.mark.parametrize("split,utterances,dialogues", [("train", 9989, 1038), ("dev", 1109, 114),
                                                        ("test", 2610, 280)])
def test_real_counts_and_order(split, utterances, dialogues):
    ds = meld.read_split(MELD_DIR, split)
    assert sum(len(d) for d in ds) == utterances
    assert len(ds) == dialogues
    ids = [d.dialogue_id for d in ds]
    assert ids == sorted(ids)
    for d in ds:
        u_ids = [u.utterance_id for u in d.utterances]
        assert u_ids == sorted(u_ids)
        assert all(u.dialogue_id == d.dialogue_id and u.text and u.speaker for u in d.utterances)


@needs_meld
def test_real_first_dialogue_and_label_counts():
    ds = meld.read_split(MELD_DIR, "dev")
    first = ds[0].utterances[0]
    assert (first.dialogue_id, first.utterance_id, first.key) == (0, 0, "dia0_utt0")
    counts = {}
    for d, i in meld.flatten(ds):
        counts[d.utterances[i].emotion] = counts.get(d.utterances[i].emotion, 0) + 1
    assert counts == {"neutral": 470, "joy": 163, "anger": 153, "surprise": 150, "sadness": 111,
                      "fear": 40, "disgust": 22}


def _write(path: Path, rows: str, encoding: str = "utf-8") -> None:
    header = "Sr No.,Utterance,Speaker,Emotion,Sentiment,Dialogue_ID,Utterance_ID,Season,Episode,StartTime,EndTime\n"
    path.write_bytes((header + rows).encode(encoding))


def test_quoting_encodings_and_order(tmp_path):
    rows = ('2,"He said, ""no""\nand left.",Joey,Anger,negative,3,1,1,1,"00:00:01,000","00:00:02,000"\n'
            "1,It’s fine,Ross,neutral,neutral,3,0,1,1,0,0\n"
            "3,Hi,Rachel,joy,positive,1,0,1,1,0,0\n")
    _write(tmp_path / "dev_sent_emo.csv", rows, "cp1252")
    ds = meld.read_split(tmp_path, "dev")
    assert [d.dialogue_id for d in ds] == [1, 3]
    joey = ds[1].utterances[1]
    assert joey.text == 'He said, "no" and left.'
    assert joey.emotion == "anger" and joey.start == "00:00:01,000"
    assert ds[1].utterances[0].text == "It’s fine"
    # UTF-8 read as cp1252 and saved again (mojibake) is repaired.
    _write(tmp_path / "test_sent_emo.csv", "1,It’s fine,Ross,neutral,neutral,0,0,1,1,0,0\n".replace(
        "’", "’".encode("utf-8").decode("cp1252")))
    assert meld.read_split(tmp_path, "test")[0].utterances[0].text == "It’s fine"


def test_bad_files(tmp_path):
    with pytest.raises(meld.MeldError, match="not found"):
        meld.read_split(tmp_path, "train")
    with pytest.raises(meld.MeldError):
        meld.read_split(tmp_path, "validation")
    _write(tmp_path / "train_sent_emo.csv", "1,Hi,Ross,happy,positive,0,0,1,1,0,0\n")
    with pytest.raises(meld.MeldError, match="emotion"):
        meld.read_split(tmp_path, "train")
    _write(tmp_path / "train_sent_emo.csv", "1,Hi,Ross,joy,positive,0,0,1,1,0,0\n2,Yo,Ross,joy,positive,0,0,1,1,0,0\n")
    with pytest.raises(meld.MeldError, match="twice"):
        meld.read_split(tmp_path, "train")
    (tmp_path / "train_sent_emo.csv").write_text("a,b\n1,2\n")
    with pytest.raises(meld.MeldError, match="columns"):
        meld.read_split(tmp_path, "train")
