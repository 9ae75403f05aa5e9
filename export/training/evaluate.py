"""Evaluate an exported bundle on MELD through the runtime Engine, as the paper reports it.

Torch-free: the bundle's ONNX graphs run in the same ``Engine`` the server uses. Every dialogue is
played in order: ``engine.reset()`` at its start, then each utterance is one ``engine.on_turn``
(speaker name included), so each utterance sees its previous turns as context exactly as at
deployment. ``prompt="training"`` uses the manifest's training prompt (speaker names, as the paper
trains and evaluates); ``"deployment"`` the runtime's default (no speaker names).

Faces: with ``videos_dir`` (MELD clips ``dia{D}_utt{U}.mp4``) each clip's frames are pushed into
the engine before its turn, so the detector, the active-speaker rule, the face preprocessing and
the face encoder run as deployed. Without it the turns carry no frames: text only (face mask 0).
"""

from __future__ import annotations

import csv
import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from ugotme.runtime.engine import Engine, EngineOptions
from ugotme.runtime.errors import UGotMeError
from ugotme.runtime.bundle.manifest import LABELS

from ugotme.export.training import meld
from ugotme.export.training.metrics import F1Report, f1_report

log = logging.getLogger(__name__)

# Seconds between consecutive utterances on the evaluation clock (frame windows never overlap).
_GAP = 1.0

__all__ = ["EvalOptions", "EvalResult", "Prediction", "evaluate_bundle", "write_predictions"]


@dataclass
class EvalOptions:
    bundle_dir: Path
    meld_dir: Path
    split: str = "test"
    videos_dir: Optional[Path] = None
    predictions: Optional[Path] = None
    prompt: str = "training"  # "training" | "deployment"
    precision: str = "fp32"  # "fp32" | "int8" | "auto"
    limit_dialogues: int = 0
    threads: int = 1
    json_path: Optional[Path] = None


@dataclass
class Prediction:
    dialogue_id: int
    utterance_id: int
    predicted: str
    gold: str
    used_faces: bool
    probabilities: list[float]  # LABELS order


@dataclass
class EvalResult:
    report: F1Report
    predictions: list[Prediction] = field(default_factory=list)
    faces_used: int = 0
    seconds: float = 0.0
    bundle_version: str = ""
    untrained_components: list[str] = field(default_factory=list)
    precisions: dict[str, str] = field(default_factory=dict)  # role -> precision of the file run


def chosen_precisions(bundle_dir: Path, precision: str) -> dict[str, str]:
    """Which precision each graph runs with under ``precision`` (as the runtime chooses files)."""
    from ugotme.runtime.bundle.manifest import Manifest

    m = Manifest.load(Path(bundle_dir))
    return {role: ("int8" if precision in ("auto", "int8") and "int8" in g.files else "fp32")
            for role, g in m.graphs.items()}


def _clip_frames(videos_dir: Path, key: str) -> list[np.ndarray]:
    """BGR frames (H, W, 3) uint8 of ``<key>.mp4`` (empty when the clip is missing)."""
    import cv2

    path = Path(videos_dir) / f"{key}.mp4"
    if not path.is_file():
        return []
    cap = cv2.VideoCapture(str(path))
    frames = []
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            frames.append(frame)
    finally:
        cap.release()
    return frames


def evaluate_bundle(opts: EvalOptions) -> EvalResult:
    """Play every dialogue of ``opts.split`` through the engine; per-class and weighted F1."""
    if opts.prompt not in ("training", "deployment"):
        raise UGotMeError(f"prompt {opts.prompt!r} not in ('training', 'deployment')")
    dialogues = meld.read_split(Path(opts.meld_dir), opts.split)
    if opts.limit_dialogues > 0:
        dialogues = dialogues[:opts.limit_dialogues]
    total = sum(len(d) for d in dialogues)
    engine_opts = EngineOptions(precision=opts.precision, turn_threads=opts.threads,
                                vision_threads=opts.threads, worker=False, prompt=opts.prompt,
                                vision_stride="off")
    t0 = time.monotonic()
    preds: list[Prediction] = []
    clock = 0.0
    with Engine.from_bundle(opts.bundle_dir, engine_opts) as engine:
        version, untrained = engine.bundle_version, list(engine.untrained_components)
        for d in dialogues:
            engine.reset()
            for u in d.utterances:
                start = clock
                if opts.videos_dir is not None:
                    frames = _clip_frames(Path(opts.videos_dir), u.key)
                    for i, frame in enumerate(frames):
                        h, w = frame.shape[:2]
                        engine.push_frame(frame, start + i * 0.04, i, "bgr8", w, h)
                    clock += 0.04 * len(frames)
                end = clock
                result = engine.on_turn(u.text, start, end, speaker=u.speaker)
                clock += _GAP
                probs = [result.probabilities[lab] for lab in LABELS]
                preds.append(Prediction(u.dialogue_id, u.utterance_id, result.emotion or "", u.emotion,
                                        result.used_faces, probs))
                if len(preds) % 250 == 0:
                    log.info("%d/%d utterances (%.0f s)", len(preds), total, time.monotonic() - t0)
    gold = [LABELS.index(p.gold) for p in preds]
    pred = [LABELS.index(p.predicted) for p in preds]
    result = EvalResult(f1_report(gold, pred), preds, sum(p.used_faces for p in preds),
                        time.monotonic() - t0, version, untrained,
                        chosen_precisions(Path(opts.bundle_dir), opts.precision))
    log.info("MELD %s through %s (%s, %s prompt): w-F1 %.2f over %d utterances in %.0f s", opts.split,
             version, opts.precision, opts.prompt, result.report.weighted_f1, len(preds), result.seconds)
    if opts.predictions is not None:
        write_predictions(opts.predictions, preds)
    if opts.json_path is not None:
        Path(opts.json_path).write_text(json.dumps({
            "bundle": str(opts.bundle_dir), "bundle_version": version, "split": opts.split,
            "precision": opts.precision, "prompt": opts.prompt, "faces_used": result.faces_used,
            "untrained_components": untrained, "seconds": round(result.seconds, 1),
            "graph_precisions": result.precisions,
            "report": asdict(result.report)}, indent=2) + "\n", encoding="utf-8")
    return result


def write_predictions(path: Path, preds: list[Prediction]) -> None:
    """CSV: dialogue_id, utterance_id, predicted, gold, used_faces, p_<label> for the 7 labels."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["dialogue_id", "utterance_id", "predicted", "gold", "used_faces"]
                   + [f"p_{lab}" for lab in LABELS])
        for p in preds:
            w.writerow([p.dialogue_id, p.utterance_id, p.predicted, p.gold, int(p.used_faces)]
                       + [f"{v:.5f}" for v in p.probabilities])
    log.info("wrote %d predictions to %s", len(preds), path)
