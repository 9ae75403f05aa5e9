"""Labels of recorded sessions: the storage (labels.jsonl: append-only, last wins, torn tail, 0600,
refusals as codes), the CSV import/export of `ugotme label`, and the HTTP side of `ugotme review`
and of the live view (POST /label, GET /frame) on real loopback sockets."""

from __future__ import annotations

import json
import shutil
import socket
import stat
import threading
from pathlib import Path

import pytest

from recorded_session import FACES, HUMAN, LABELS, jpeg, record_session
from sse_client import SSEReader, http_get
from test_server import wait_for
from ugotme.cli import main
from ugotme.runtime.bundle import manifest
from ugotme.server.label_cli import ReviewCommand, run_review
from ugotme.server.label_csv import CsvCode
from ugotme.server.labels import (LABELS_FILE, SKIP, LabelError, LabelErrorCode, TurnLabel, append_label,
                                  read_labels)
from ugotme.server.recorder import RecordOptions, SessionRecorder
from ugotme.server.view import OperatorView, ViewOptions
from ugotme.server.view.labelling import RecorderDesk
from ugotme.server.view.review import ReviewOptions, ReviewView


@pytest.fixture
def session(tmp_path: Path) -> Path:
    return record_session(tmp_path / "rec")


def test_the_bundle_labels_are_the_test_labels() -> None:
    assert LABELS == manifest.LABELS


def test_round_trip_last_label_wins_file_private(session: Path) -> None:
    append_label(session, TurnLabel(2, "joy", "ann", 1.0), LABELS)
    append_label(session, TurnLabel(4, "fear", "bob", 2.0), LABELS)
    append_label(session, TurnLabel(2, "sadness", "bob", 3.0), LABELS)
    append_label(session, TurnLabel(5, SKIP, "ann", 4.0), LABELS)
    got = read_labels(session)
    assert got == {2: TurnLabel(2, "sadness", "bob", 3.0), 4: TurnLabel(4, "fear", "bob", 2.0),
                   5: TurnLabel(5, SKIP, "ann", 4.0)}
    path = session / LABELS_FILE
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    lines = path.read_bytes().splitlines()
    assert len(lines) == 4 and json.loads(lines[0]) == {"turn_id": 2, "label": "joy", "annotator": "ann",
                                                         "labelled_at": 1.0}


def test_a_torn_last_line_is_skipped_and_the_next_label_stays_whole(session: Path) -> None:
    append_label(session, TurnLabel(2, "joy", "ann", 1.0), LABELS)
    with open(session / LABELS_FILE, "ab") as f:  # a crash in the middle of a write
        f.write(b'{"turn_id": 4, "label": "an')
    assert read_labels(session) == {2: TurnLabel(2, "joy", "ann", 1.0)}
    append_label(session, TurnLabel(4, "anger", "ann", 2.0), LABELS)
    assert read_labels(session) == {2: TurnLabel(2, "joy", "ann", 1.0), 4: TurnLabel(4, "anger", "ann", 2.0)}


@pytest.mark.parametrize("label, code", [
    (TurnLabel(2, "happy", "ann", 1.0), LabelErrorCode.UNKNOWN_LABEL),
    (TurnLabel(1, "joy", "ann", 1.0), LabelErrorCode.NOT_HUMAN_TURN),
    (TurnLabel(99, "joy", "ann", 1.0), LabelErrorCode.UNKNOWN_TURN),
    (TurnLabel(2, "joy", "ann", float("nan")), LabelErrorCode.BAD_FIELD),
])
def test_refused_labels_name_their_code_and_write_nothing(session: Path, label: TurnLabel,
                                                          code: LabelErrorCode) -> None:
    with pytest.raises(LabelError) as err:
        append_label(session, label, LABELS)
    assert err.value.code is code
    assert not (session / LABELS_FILE).exists()


def test_a_folder_that_is_not_a_session_is_refused(tmp_path: Path) -> None:
    with pytest.raises(LabelError) as err:
        append_label(tmp_path, TurnLabel(2, "joy", "ann", 1.0), LABELS)
    assert err.value.code is LabelErrorCode.NOT_A_SESSION


def _two_sessions(tmp_path: Path) -> tuple[Path, Path, Path]:
    root = tmp_path / "recordings"
    root.mkdir()
    a = shutil.move(str(record_session(tmp_path / "ra")), str(root / "20261218T100000Z-001"))
    b = shutil.move(str(record_session(tmp_path / "rb")), str(root / "20261218T110000Z-001"))
    return root, Path(a), Path(b)


def test_csv_import_then_export_round_trips(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    root, a, b = _two_sessions(tmp_path)
    csv_in = tmp_path / "in.csv"
    csv_in.write_text(f"session,turn_id,label\n{a.name},2,joy\n{a.name},4,fear\n{b.name},5,skip\n"
                      f"{a.name},2,sadness\n", encoding="utf-8")
    assert main(["label", str(root), "--import", str(csv_in), "--annotator", "ann"]) == 0
    assert "imported 4 labels" in capsys.readouterr().out
    assert {k: v.label for k, v in read_labels(a).items()} == {2: "sadness", 4: "fear"}
    assert read_labels(a)[2].annotator == "ann"
    out = tmp_path / "out.csv"
    assert main(["label", str(root), "--export", str(out)]) == 0
    assert out.read_text(encoding="utf-8") == (f"session,turn_id,label\n{a.name},2,sadness\n{a.name},4,fear\n"
                                               f"{b.name},5,skip\n")
    capsys.readouterr()
    assert main(["label", str(a), "--export", "-"]) == 0  # one session folder works too
    assert capsys.readouterr().out == f"session,turn_id,label\n{a.name},2,sadness\n{a.name},4,fear\n"


def test_csv_import_refuses_bad_lines_by_file_and_line_and_writes_nothing(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    root, a, b = _two_sessions(tmp_path)
    csv_in = tmp_path / "bad.csv"
    csv_in.write_text(f"session,turn_id,label\n{a.name},2,joy\n{a.name},2,happy\nnope,2,joy\n"
                      f"{b.name},1,joy\n{b.name},77,joy\n{b.name},x,joy\n{b.name},4,fear\n", encoding="utf-8")
    assert main(["label", str(root), "--import", str(csv_in)]) == 2
    err = capsys.readouterr().err
    assert f"{csv_in}:3: session {a.name}: unknown label 'happy'" in err
    assert f"{csv_in}:4: no session 'nope' here" in err
    assert f"{csv_in}:5: session {b.name}: turn 1 is the robot's own sentence" in err
    assert f"{csv_in}:6: session {b.name}: no turn 77" in err
    assert f"{csv_in}:7: turn_id 'x' is not an integer" in err
    assert f"{csv_in}:2:" not in err and f"{csv_in}:8:" not in err
    assert not (a / LABELS_FILE).exists() and not (b / LABELS_FILE).exists()


def test_csv_problem_codes_and_a_bad_header(tmp_path: Path, session: Path) -> None:
    from ugotme.server.label_csv import parse_labels_csv

    sessions = {session.name: session}
    _, problems = parse_labels_csv(f"session,turn_id,label\n{session.name},2,happy\nzz,2,joy\n{session.name},3,joy\n",
                                   sessions, LABELS, "ann", 1.0)
    assert [(p.line, p.code) for p in problems] == [(2, LabelErrorCode.UNKNOWN_LABEL), (3, CsvCode.UNKNOWN_SESSION),
                                                     (4, LabelErrorCode.NOT_HUMAN_TURN)]
    _, problems = parse_labels_csv("who,what\n", sessions, LABELS, "ann", 1.0)
    assert [(p.line, p.code) for p in problems] == [(1, CsvCode.BAD_HEADER)]


def _post(port: int, path: str, body: bytes, ctype: str = "application/json",
          origin: str | None = None, host: str = "127.0.0.1") -> tuple[int, dict]:
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    try:
        head = (f"POST {path} HTTP/1.1\r\nHost: {host}:{port}\r\nContent-Type: {ctype}\r\n"
                f"Content-Length: {len(body)}\r\nConnection: close\r\n" + (f"Origin: {origin}\r\n" if origin else ""))
        sock.sendall(head.encode() + b"\r\n" + body)
        data = b""
        while chunk := sock.recv(1 << 16):
            data += chunk
    finally:
        sock.close()
    head_bytes, _, payload = data.partition(b"\r\n\r\n")
    status = int(head_bytes.split()[1])
    try:
        return status, json.loads(payload)
    except json.JSONDecodeError:
        return status, {"text": payload.decode()}


def test_review_serves_the_session_and_stores_posted_labels(session: Path) -> None:
    review = ReviewView(ReviewOptions(session, "ann", ViewOptions(port=0))).start()
    reader = None
    try:
        port = review.port
        reader = SSEReader(port)
        hello = reader.next_event(name="hello").data
        assert hello["mode"] == "review" and hello["labelling"]["enabled"] and hello["labelling"]["done"] == {}
        assert hello["labelling"]["labels"] == list(LABELS) and hello["review"]["human_turns"] == len(HUMAN)
        turns = [reader.next_event(name="turn").data for _ in range(6)]
        assert [t["result"]["turn_id"] for t in turns] == [1, 2, 3, 4, 5, 6]
        t2 = turns[1]
        assert [f[1] for f in t2["frames"]] == [0, 1, 2, 3] and t2["result"]["faces_used"][0]["seq"] == FACES[2].seq
        status, headers, body = http_get(port, "/frame?i=1")
        assert status == 200 and headers["content-type"] == "image/jpeg" and body == jpeg(1)
        assert http_get(port, "/frame?i=10")[0] == 404

        origin = f"http://127.0.0.1:{port}"
        status, reply = _post(port, "/label", b'{"turn_id": 2, "label": "joy"}', origin=origin)
        assert status == 200 and reply["ok"] and reply["label"]["annotator"] == "ann"
        assert reader.next_event(name="label").data["turn_id"] == 2  # every open page hears of it
        status, reply = _post(port, "/label", b'{"turn_id": 2, "label": "happy"}')
        assert status == 400 and reply["error"] == "unknown_label"
        status, reply = _post(port, "/label", b'{"turn_id": 3, "label": "joy"}')
        assert status == 400 and reply["error"] == "not_human_turn"
        assert _post(port, "/label", b'{"turn_id": 4}')[1]["error"] == "bad_field"
        assert _post(port, "/label", b'{"turn_id": 4, "label": "joy"}', origin="http://evil.example")[0] == 403
        assert _post(port, "/label", b'{"turn_id": 4, "label": "joy"}', host="evil.example",  # DNS rebinding
                     origin=f"http://evil.example:{port}")[0] == 403
        assert _post(port, "/label", b"turn_id=4&label=joy", ctype="application/x-www-form-urlencoded")[0] == 415
        assert _post(port, "/", b"{}")[0] == 405
        assert {k: v.label for k, v in read_labels(session).items()} == {2: "joy"}
        reader.close()
        reader = SSEReader(port)  # a page opened later reads the labels in its hello
        assert reader.next_event(name="hello").data["labelling"]["done"] == {"2": "joy"}
    finally:
        if reader is not None:
            reader.close()
        review.close()


def test_review_with_a_token_refuses_posts_without_it(session: Path) -> None:
    review = ReviewView(ReviewOptions(session, "ann", ViewOptions(port=0, token="t0ken"))).start()
    try:
        assert _post(review.port, "/label", b'{"turn_id": 2, "label": "joy"}')[0] == 403
        assert _post(review.port, "/label?token=t0ken", b'{"turn_id": 2, "label": "joy"}')[0] == 200
        assert http_get(review.port, "/frame?i=0")[0] == 403
    finally:
        review.close()


def test_the_review_command_prints_its_address_and_stops(session: Path, tmp_path: Path) -> None:
    import io

    out, stop, rc = io.StringIO(), threading.Event(), []
    t = threading.Thread(target=lambda: rc.append(run_review(ReviewCommand(session.parent, port=0), out, stop)),
                         daemon=True)
    t.start()
    try:
        assert wait_for(lambda: "http://127.0.0.1:" in out.getvalue(), timeout=10), out.getvalue()
        port = int(out.getvalue().rsplit(":", 1)[1].split("/")[0])
        assert http_get(port, "/")[0] == 200 and http_get(port, "/label.js")[0] == 200
    finally:
        stop.set()
        t.join(10)
    assert rc == [0]
    root, _, _ = _two_sessions(tmp_path)
    assert run_review(ReviewCommand(root, port=0), io.StringIO()) == 2  # two sessions: name one


def test_the_live_view_labels_into_the_recording_or_says_why_not(tmp_path: Path) -> None:
    plain = OperatorView(ViewOptions(port=0)).start()
    try:
        reader = SSEReader(plain.port)
        labelling = reader.next_event(name="hello").data["labelling"]
        reader.close()
        assert not labelling["enabled"] and "serve --record" in labelling["reason"]
        status, reply = _post(plain.port, "/label", b'{"turn_id": 2, "label": "joy"}')
        assert status == 409 and reply["error"] == "labelling_off"
    finally:
        plain.close()

    from recorded_session import TURNS, answer

    rec = SessionRecorder(RecordOptions(tmp_path / "live", frames="none"), {}, {"name": "t"})
    view = OperatorView(ViewOptions(port=0), RecorderDesk(rec, "ann", LABELS)).start()
    try:
        for turn in TURNS[:2]:
            rec.on_turn(answer(*turn))
        assert wait_for(lambda: rec.session_of(2) is not None, timeout=5)
        status, reply = _post(view.port, "/label", b'{"turn_id": 2, "label": "surprise"}')
        assert status == 200, reply
        assert _post(view.port, "/label", b'{"turn_id": 4, "label": "joy"}')[1]["error"] == "unknown_turn"
        assert {k: v.label for k, v in read_labels(rec.session_of(2)).items()} == {2: "surprise"}
        reader = SSEReader(view.port)
        assert reader.next_event(name="hello").data["labelling"]["done"] == {"2": "surprise"}
        reader.close()
    finally:
        view.close()
        rec.close()
