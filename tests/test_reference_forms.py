"""The paper's checkpoint files in each of the three forms people hold them, exported in a fresh
interpreter where ``import omegaconf`` fails, against the torch forward; malicious pickles run
nothing; an optimizer state is never read into memory."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.export

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")
sys.path.insert(0, str(Path(__file__).parent))  # tests/reference_checkpoint.py

from reference_checkpoint import (add_fitting_tokenizer, reference_state_dict,  # noqa: E402
                                  write_training_file)

from ugotme.export.models.checkpoint import CheckpointError, load_checkpoint  # noqa: E402

MELD_DIR = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "meld"
NO_OMEGACONF = "import sys; sys.modules['omegaconf'] = None  # any 'import omegaconf' now fails\n"


def _meld() -> Path:
    if not (MELD_DIR / "train_sent_emo.csv").is_file():
        pytest.skip(f"MELD transcripts not found in {MELD_DIR}")
    return MELD_DIR.resolve()


@pytest.fixture(scope="module")
def forms(tmp_path_factory) -> dict:
    """One random reference model saved the three ways (the training file needs omegaconf to WRITE)."""
    pytest.importorskip("omegaconf")
    root = tmp_path_factory.mktemp("forms")
    text_dir = root / "text"
    state = reference_state_dict(text_dir, seed=5)
    add_fitting_tokenizer(text_dir, _meld())
    files = {"training file": root / "vle_model.pth", "model wrapper": root / "wrapped.pth",
             "bare state dict": root / "state_dict.pth"}
    write_training_file(files["training file"], state, neutral_norm=1)
    torch.save({"model": state}, files["model wrapper"])
    torch.save(state, files["bare state dict"])
    return {"root": root, "text_dir": text_dir, "state": state, "files": files}


def _run_child(code: str, *args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", NO_OMEGACONF + textwrap.dedent(code), *args],
                          capture_output=True, text=True, timeout=timeout)


LOADS_CODE = """
    import json
    try:
        import omegaconf  # noqa: F401
        raise SystemExit("omegaconf is importable")
    except ImportError:
        pass
    from ugotme.export.models.checkpoint import load_checkpoint
    files, text_dir, runs = json.loads(sys.argv[1]), sys.argv[2], json.loads(sys.argv[3])
    out = {}
    for form, path in files.items():
        lc = load_checkpoint(path, text_encoder_dir=text_dir)
        out[form] = {"form": lc.form, "fmt": lc.fmt, "options": lc.options,
                     "others": lc.info["other_top_level_keys"],
                     "sum": float(sum(float(v.double().sum()) for v in lc.model.state_dict().values()))}
    print("loads " + json.dumps(out), flush=True)
"""
EXPORT_CODE = """
    from ugotme.cli import main
    codes = {form: main(argv) for form, argv in runs.items()}
    print("exports " + json.dumps({"codes": codes, "omegaconf": sys.modules.get("omegaconf") is not None}))
"""


@pytest.fixture(scope="module")
def no_omegaconf_child(forms) -> dict:
    """One fresh interpreter where ``import omegaconf`` fails: it loads each form, then runs
    `ugotme export` (the README's command) on the training file, whose setting is read from the
    file (the other forms hold the same weights, checked by the loads; their flag path is checked
    in test_the_neutral_norm_flag_decides_for_the_forms_that_do_not_record_it). One interpreter
    for both: each start imports torch and transformers afresh."""
    root, text_dir = forms["root"], forms["text_dir"]
    flags: dict[str, list[str]] = {"training file": []}
    runs = {form: ["export", "--checkpoint", str(forms["files"][form]), "--text-encoder", str(text_dir),
                   "--meld-dir", str(_meld()), "--out", str(root / f"bundle-{form.replace(' ', '-')}"), *flags[form]]
            for form in flags}
    files = {k: str(v) for k, v in forms["files"].items()}
    proc = _run_child(LOADS_CODE + EXPORT_CODE, json.dumps(files), str(text_dir), json.dumps(runs))
    said = {}
    for line in proc.stdout.splitlines():
        word, _, rest = line.partition(" ")
        if word in ("loads", "exports"):
            said[word] = json.loads(rest)
    return {"proc": proc, "runs": runs, **said}


def test_each_form_loads_without_omegaconf(no_omegaconf_child):
    proc = no_omegaconf_child["proc"]
    assert "loads" in no_omegaconf_child, (proc.returncode, proc.stdout[-2000:], proc.stderr[-3000:])
    got = no_omegaconf_child["loads"]
    sums = {form: r["sum"] for form, r in got.items()}
    assert len(set(sums.values())) == 1  # the same weights from every form
    assert {form: (r["fmt"], r["form"]) for form, r in got.items()} == {
        f: ("reference", f) for f in ("training file", "model wrapper", "bare state dict")}
    opt = got["training file"]["options"]
    assert opt["train"]["vfeat_neutral_norm"] == 1 and opt["data"]["transform"]["mean"] == [0.5, 0.5, 0.5]
    assert opt["cwd"] == "${hydra:runtime.cwd}"  # plain values, interpolations left unresolved
    assert got["training file"]["others"] == ["opt", "optimizer"] and got["bare state dict"]["others"] == []


def _logits_from_bundle(bundle_dir: Path, ids, tmask, faces, fmask) -> np.ndarray:
    from ugotme.runtime.bundle.loader import open_bundle

    s = open_bundle(bundle_dir).sessions
    states = s["text_encoder"].run(None, {"input_ids": ids, "attention_mask": tmask})[0]
    emb = np.zeros((ids.shape[0], fmask.shape[1], 512), np.float32)
    emb[fmask == 1] = s["face_encoder"].run(None, {"faces": faces[fmask == 1]})[0]
    return s["fusion"].run(None, {"text_states": states, "text_mask": tmask, "face_embeddings": emb,
                                  "face_mask": fmask})[0]


@pytest.mark.slow
def test_each_form_exports_without_omegaconf_and_matches_the_torch_forward(forms, no_omegaconf_child):
    """`ugotme export` (the README's command) on each form in an interpreter without omegaconf."""
    from ugotme.export.models.reference_preprocess import REFERENCE_TEXT_REPLACEMENTS
    from ugotme.runtime.bundle.manifest import Manifest
    from ugotme.runtime.text.prompt import pad_batch

    root, text_dir = forms["root"], forms["text_dir"]
    proc, runs = no_omegaconf_child["proc"], no_omegaconf_child["runs"]
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = no_omegaconf_child["exports"]
    assert result == {"codes": {f: 0 for f in runs}, "omegaconf": False}, proc.stderr[-3000:]
    assert "neutral normalisation on: from the checkpoint's train.vfeat_neutral_norm=1" in proc.stderr

    want_mode = {"training file": "uint8_wrap_delta_first_face"}
    model = load_checkpoint(forms["files"]["model wrapper"], text_encoder_dir=text_dir).model
    rng = np.random.default_rng(11)
    ids, tmask = pad_batch([rng.integers(4, 900, n) for n in (12, 40)], 256, 1)
    faces = rng.random((2, 100, 3, 160, 160), dtype=np.float32) * 2 - 1
    fmask = np.zeros((2, 100), np.int64)
    fmask[0, :3] = 1
    fmask[1, :1] = 1
    with torch.no_grad():
        ref = model(torch.from_numpy(ids), torch.from_numpy(faces), torch.from_numpy(fmask)).numpy()
    for form in runs:
        bundle = root / f"bundle-{form.replace(' ', '-')}"
        m = Manifest.load(bundle)
        assert (m.face.channel_order, m.face.interpolation, m.face.neutral_normalisation) == \
            ("BGR", "area_down_cubic_up", want_mode[form])
        assert m.face.pixel_scale == pytest.approx(1 / 127.5) and m.face.pixel_offset == 127.5
        assert [tuple(p) for p in m.text.text_replacements] == REFERENCE_TEXT_REPLACEMENTS
        assert form in m.description
        got = _logits_from_bundle(bundle, ids, tmask, faces, fmask)
        assert np.abs(got - ref).max() <= 1e-4, form
    _exact_mode_matches_the_reference(root / "bundle-training-file", ids, tmask, faces, fmask, ref)


def test_the_neutral_norm_flag_decides_for_the_forms_that_do_not_record_it(forms, tmp_path, caplog):
    """The model wrapper and the bare state dict say nothing of neutral normalisation: the flag
    decides the bundle's face preprocessing (what the export writes into the manifest)."""
    import logging

    from ugotme.export.graphs.bundle_writer import ExportOptions, _checkpoint_source

    for form, on, mode in (("model wrapper", False, "none"), ("bare state dict", True, "uint8_wrap_delta_first_face")):
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="ugotme.export.graphs.bundle_writer"):
            src = _checkpoint_source(ExportOptions(out=tmp_path / form.replace(" ", "-"),
                                                   checkpoint=forms["files"][form], fmt="reference",
                                                   text_encoder_dir=forms["text_dir"], neutral_norm=on))
        assert src.face is not None and src.face.neutral_normalisation == mode, form
        said = f"--neutral-norm {'on' if on else 'off'}"
        assert f"neutral normalisation {'on' if on else 'off'}: from the export flag ({said})" in caplog.text
        assert said in src.notes["face_encoder"]


def _exact_mode_matches_the_reference(path: Path, ids, tmask, faces, fmask, ref) -> None:
    """A reference checkpoint exports in exact mode (256 tokens, 100 slots), trained, its whole
    forward gated; RoBERTa's pads share one state, so the runtime's short run equals the padded one."""
    from ugotme.runtime.bundle.loader import open_bundle
    from ugotme.runtime.bundle.manifest import PAD_STATES_SHARED, Manifest
    from ugotme.runtime.text.encoder import TextEncoder

    m = Manifest.load(path)
    assert (m.fusion.variant, m.fusion.padding, m.fusion.text_tokens, m.fusion.max_frames) == \
        ("reference", "exact", 256, 100)
    assert m.untrained_components == []
    s = open_bundle(path).sessions
    shapes = {i.name: i.shape for i in s["fusion"].get_inputs()}
    assert shapes["text_states"] == ["batch", 256, 64] and shapes["face_embeddings"] == ["batch", 100, 512]
    whole = [x for x in m.graphs["fusion"].files["fp32"].gates if x.name.startswith("whole VL2E forward")]
    assert whole[0].value < 1e-5
    states = s["text_encoder"].run(None, {"input_ids": ids, "attention_mask": tmask})[0]
    assert m.text.pad_states == PAD_STATES_SHARED
    assert all(any("one pad vs padded" in g.name and g.passed for g in f.gates)
               for f in m.graphs["text_encoder"].files.values())
    short = TextEncoder(s["text_encoder"], m.graphs["text_encoder"], m.text).encode(ids, tmask)
    assert np.abs(short - states).max() <= 1e-6 * np.abs(states).max()
    emb = np.zeros((ids.shape[0], 100, 512), np.float32)
    emb[fmask == 1] = s["face_encoder"].run(None, {"faces": faces[fmask == 1]})[0]
    got = s["fusion"].run(None, {"text_states": states, "text_mask": tmask, "face_embeddings": emb,
                                 "face_mask": fmask})[0]
    assert np.abs(got - ref).max() < 1e-5


# --- what is refused, and what never runs ------------------------------------------------------

class _Evil:
    """Unpickling this runs code: it writes a marker file."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').write('ran')",))


def test_malicious_pickle_is_refused_and_runs_nothing(forms, tmp_path: Path):
    state, text_dir = forms["state"], forms["text_dir"]
    marker = tmp_path / "ran.txt"
    cases = {"in the model": {"model": {**state, "evil": _Evil(marker)}},
             "beside the model": {"model": state, "hook": _Evil(marker)},
             "the whole file": _Evil(marker)}
    for name, payload in cases.items():
        path = tmp_path / f"{name.replace(' ', '_')}.pth"
        torch.save(payload, path)
        with pytest.raises(CheckpointError, match="builtins.exec") as err:
            load_checkpoint(path, text_encoder_dir=text_dir)
        assert "--trust-pickle" in str(err.value), name
        assert not marker.exists(), name
    # Under 'opt' a foreign object is an inert stand-in: the file loads and nothing runs.
    path = tmp_path / "opt.pth"
    torch.save({"opt": _Evil(marker), "model": state}, path)
    assert load_checkpoint(path, text_encoder_dir=text_dir).form == "training file"
    assert not marker.exists()
    # The marker does detect execution: full unpickling, asked for, runs the payload.
    with pytest.raises(CheckpointError, match="top level is a NoneType"):  # what exec returned
        load_checkpoint(tmp_path / "the_whole_file.pth", text_encoder_dir=text_dir, allow_pickle=True)
    assert marker.read_text() == "ran"


def test_optimizer_state_is_not_read_into_memory(forms, tmp_path: Path):
    """A 400 MB Adam state beside the model costs no memory: peak RSS as without it."""
    state, text_dir = forms["state"], forms["text_dir"]
    big = {"state": {0: {"step": torch.tensor(3.0), "exp_avg": torch.ones(50_000_000),
                         "exp_avg_sq": torch.ones(50_000_000)}},
           "param_groups": [{"lr": 4e-7, "weight_decay": 0.05, "params": [0]}]}
    with_opt, without = tmp_path / "with_opt.pth", tmp_path / "without.pth"
    torch.save({"opt": {"train": {"vfeat_neutral_norm": 0}}, "model": state, "optimizer": big}, with_opt)
    torch.save({"opt": {"train": {"vfeat_neutral_norm": 0}}, "model": state}, without)
    del big
    code = """
        import resource
        from ugotme.export.models.checkpoint import load_checkpoint
        lc = load_checkpoint(sys.argv[1], text_encoder_dir=sys.argv[2])
        print(lc.form, ",".join(lc.info["other_top_level_keys"]),
              resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024)
    """
    peaks = {}
    for path, others in ((without, "opt"), (with_opt, "opt,optimizer")):
        proc = _run_child(code, str(path), str(text_dir))
        assert proc.returncode == 0, proc.stderr[-3000:]
        form, keys, peak = proc.stdout.strip().splitlines()[-1].rsplit(" ", 2)
        assert (form, keys) == ("training file", others)
        peaks[path.name] = int(peak)
    assert peaks["with_opt.pth"] - peaks["without.pth"] < 100, peaks  # MB; materialised: +400
