"""`ugotme detect` (runtime/cli/detect.py) and bundle.open_graphs."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("onnx")  # the stub bundle is written with the onnx package

from ugotme.cli import main
from ugotme.runtime.bundle.loader import BundleOptions, open_graphs
from ugotme.runtime.errors import ManifestError

sys.path.insert(0, str(Path(__file__).parent))
from stubs.make_stub_bundle import make_stub_bundle
from vision_scenes import MTCNN_ROLES, astronaut_rgb, mtcnn_dir, speaker_scene  # noqa: F401


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    d = tmp_path_factory.mktemp("images")
    scene, centre = speaker_scene()
    cv2.imwrite(str(d / "scene.jpg"), np.ascontiguousarray(scene[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 95])
    cv2.imwrite(str(d / "astronaut.png"), np.ascontiguousarray(astronaut_rgb()[:, :, ::-1]))
    cv2.imwrite(str(d / "empty.jpg"), np.full((240, 320, 3), 128, np.uint8))
    data = (d / "scene.jpg").read_bytes()
    (d / "truncated.jpg").write_bytes(data[: len(data) // 2])
    (d / "notes.txt").write_text("not an image")
    return d, centre


@pytest.fixture(scope="module")
def real_bundle(mtcnn_dir, tmp_path_factory):
    """A stub bundle whose three MTCNN graphs are the real ones; its text encoder is removed to
    show that detect never needs it."""
    out = make_stub_bundle(tmp_path_factory.mktemp("bundle") / "b",
                           mtcnn_files={r: mtcnn_dir / f"{r}.onnx" for r in MTCNN_ROLES})
    (out / "text_encoder.onnx").unlink()
    return out


def _lines(text):
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def test_detect_prints_one_line_per_image(real_bundle, images, capsys):
    d, centre = images
    rc = main(["--log-level", "WARNING", "detect", "--bundle", str(real_bundle), str(d / "scene.jpg"),
               str(d / "astronaut.png"), str(d / "empty.jpg")])
    out, err = capsys.readouterr()
    assert rc == 0, err
    scene, astro, empty = _lines(out)
    assert scene["image"].endswith("scene.jpg") and (scene["width"], scene["height"]) == (1280, 720)
    assert len(scene["faces"]) == 3 and scene["ms"] > 0
    for f in scene["faces"]:
        assert len(f["box"]) == 4 and 0.9 < f["score"] <= 1.0
        assert len(f["landmarks"]) == 5 and all(len(p) == 2 for p in f["landmarks"])
    active = scene["faces"][scene["active"]]
    assert centre[0] <= (active["box"][0] + active["box"][2]) / 2 <= centre[2]
    assert scene["active"] != 0  # largest first: the big side face comes first, not the speaker
    assert len(astro["faces"]) == 1 and astro["active"] == 0
    assert empty["faces"] == [] and empty["active"] is None


def test_detect_reports_bad_images_and_continues(real_bundle, images, capsys):
    d, _ = images
    args = [str(d / "missing.jpg"), str(d / "truncated.jpg"), str(d / "notes.txt"), str(d / "astronaut.png")]
    rc = main(["detect", "--bundle", str(real_bundle), "--detect-max-side", "320", "--threads", "1", *args])
    out, err = capsys.readouterr()
    assert rc == 2
    lines = _lines(out)
    assert [Path(x["image"]).name for x in lines] == ["astronaut.png"] and len(lines[0]["faces"]) == 1
    for name in ("missing.jpg", "truncated.jpg", "notes.txt"):
        assert name in err
    assert "truncated JPEG" in err and "3 of 4 images failed" in err


def test_detect_max_side_maps_boxes_to_full_frame(real_bundle, images, capsys):
    d, centre = images
    main(["detect", "--bundle", str(real_bundle), str(d / "scene.jpg")])
    full = _lines(capsys.readouterr().out)[0]
    main(["detect", "--bundle", str(real_bundle), "--detect-max-side", "640", str(d / "scene.jpg")])
    small = _lines(capsys.readouterr().out)[0]
    assert len(small["faces"]) == len(full["faces"]) == 3
    for a, b in zip(small["faces"], full["faces"]):
        assert np.abs(np.array(a["box"]) - np.array(b["box"])).max() < 10
    assert small["active"] == full["active"]


def test_detect_with_stub_graphs_finds_nothing(tmp_path, images, capsys):
    # torch-free: the stub detector runs the whole cascade and finds no face
    d, _ = images
    bundle = make_stub_bundle(tmp_path / "stub")
    rc = main(["detect", "--bundle", str(bundle), str(d / "astronaut.png")])
    (line,) = _lines(capsys.readouterr().out)
    assert rc == 0 and line["faces"] == [] and line["active"] is None


def test_detect_bad_bundle(tmp_path, images, capsys):
    d, _ = images
    with pytest.raises(SystemExit) as exc:  # a missing folder: argparse's error, before anything loads
        main(["detect", "--bundle", str(tmp_path / "nowhere"), str(d / "astronaut.png")])
    assert exc.value.code == 2 and "--bundle" in capsys.readouterr().err
    assert main(["detect", "--bundle", str(tmp_path), str(d / "astronaut.png")]) == 2  # a folder, no bundle
    assert "cannot open bundle" in capsys.readouterr().err


def test_open_graphs_checks_hashes_and_roles(tmp_path):
    bundle = make_stub_bundle(tmp_path / "b")
    opened = open_graphs(bundle, MTCNN_ROLES)
    assert sorted(opened.sessions) == sorted(MTCNN_ROLES) and sorted(opened.chosen) == sorted(MTCNN_ROLES)
    with pytest.raises(ManifestError, match="unknown graph roles"):
        open_graphs(bundle, ("mtcnn_qnet",))
    with (bundle / "mtcnn_rnet.onnx").open("ab") as fh:
        fh.write(b"\0")
    with pytest.raises(ManifestError, match="sha256"):
        open_graphs(bundle, MTCNN_ROLES)
    assert open_graphs(bundle, ("mtcnn_pnet",)).sessions.keys() == {"mtcnn_pnet"}  # other files unread
    with pytest.raises(ManifestError):
        open_graphs(bundle, MTCNN_ROLES, BundleOptions(verify_hashes=False))  # no longer a valid graph
    (bundle / "mtcnn_onet.onnx").unlink()
    with pytest.raises(ManifestError, match="missing"):
        open_graphs(bundle, ("mtcnn_onet",))
