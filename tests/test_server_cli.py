"""`ugotme serve` and `ugotme keys` from the command line (argument handling and refusals; the
serving itself is tested in test_server.py)."""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

import pytest

from ugotme.cli import build_parser, main
from ugotme.server.cli import serve_options

pytestmark = pytest.mark.timeout(120)


def test_keys_command_writes_the_layout(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "keys"
    assert main(["keys", "--out", str(out), "--client", "ameca", "--client", "laptop"]) == 0
    printed = capsys.readouterr().out.split()
    assert (out / "server.key_secret").is_file() and (out / "clients" / "ameca.key").is_file()
    assert (out / "client_secrets" / "laptop.key_secret").is_file()
    assert str(out / "server.key") in printed
    assert main(["keys", "--out", str(out)]) == 2  # never overwrites existing keys


def test_serve_options_from_flags(tmp_path: Path) -> None:
    args = build_parser().parse_args(["serve", "--bundle", str(tmp_path), "--compat", "humanoidvle",
                                      "--robot", "10.0.0.5", "--robot-turn-port", "2004"])
    opts = serve_options(args)
    assert opts.server.compat == "humanoidvle" and opts.server.robot_host == "10.0.0.5"
    assert (opts.server.robot_frame_port, opts.server.robot_turn_port) == (5000, 2004)
    assert opts.server.host == "127.0.0.1"
    with pytest.raises(SystemExit):  # --compat without --robot: argparse's error (test_cli_mistakes.py)
        build_parser().parse_args(["serve", "--bundle", str(tmp_path), "--compat", "humanoidvle"])
    assert (opts.max_frame_bytes, opts.max_frame_pixels) == (1 << 20, 8192 * 8192)  # the documented defaults
    sized = serve_options(build_parser().parse_args(["serve", "--bundle", str(tmp_path), "--max-frame-mb", "3",
                                                     "--max-frame-pixels", "921600"]))
    assert (sized.max_frame_bytes, sized.max_frame_pixels) == (3 << 20, 1280 * 720)
    with pytest.raises(SystemExit):
        build_parser().parse_args(["serve", "--bundle", str(tmp_path), "--max-frame-pixels", "0"])


def test_serve_refuses_a_missing_bundle(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["serve", "--bundle", str(tmp_path / "nothing")])
    assert exc.value.code == 2 and "--bundle" in capsys.readouterr().err


def test_serve_refuses_a_bundle_it_cannot_open(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.ERROR):
        assert main(["serve", "--bundle", str(tmp_path), "--frame-port", "0", "--turn-port", "0"]) == 2
    assert any("cannot open bundle" in r.message for r in caplog.records)


@pytest.fixture(scope="module")
def stub_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("onnx")  # only to write the stub bundle
    from stubs.make_stub_bundle import make_stub_bundle

    return make_stub_bundle(tmp_path_factory.mktemp("stub") / "bundle")


def test_serve_refuses_a_public_bind_without_keys(stub_bundle: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:  # before the bundle loads
        main(["serve", "--bundle", str(stub_bundle), "--host", "0.0.0.0", "--frame-port", "0", "--turn-port", "0"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "--host" in err and "--insecure" in err


def test_serve_process_answers_and_stops_on_sigint(stub_bundle: Path) -> None:
    """A real `ugotme serve` process: describe over the wire, then SIGINT ends it with code 0."""
    import socket

    from ugotme.robot_client.link import LinkOptions, NativeLink

    ports = []
    for _ in range(2):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
    proc = subprocess.Popen([sys.executable, "-m", "ugotme", "serve", "--bundle", str(stub_bundle),
                             "--frame-port", str(ports[0]), "--turn-port", str(ports[1])],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    link = NativeLink(LinkOptions(frame_port=ports[0], turn_port=ports[1], timeout_s=60.0))
    try:
        info = link.describe()
        assert info.untrained_components and info.mode == "native"
        proc.send_signal(subprocess.signal.SIGINT)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
        assert "UNTRAINED" in err and "server stopped" in err
    finally:
        link.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
