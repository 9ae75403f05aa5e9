"""Evaluate an exported bundle on MELD through the runtime Engine, as the paper reports it.

Torch-free: the bundle's ONNX graphs run in the same ``Engine`` the server uses. Every dialogue is
played in order: ``engine.reset()`` at its start, then each utterance is one ``engine.on_turn``
(speaker name included), so each utterance sees its previous turns as context exactly as at
deployment. ``prompt="training"`` uses the manifest's training prompt (speaker names, as the paper
trains and evaluates); ``"deployment"`` the runtime's default (no speaker names).

Faces: with ``videos_dir`` (MELD clips ``dia{D}_utt{U}.mp4``) each clip's frames are pushed into
the engine before its turn, so the detector, the active-speaker rule, the face preprocessing and
the face encoder run as deployed. Without it the turns carry no frames: text only (face mask 0).

With ``ray`` the dialogues are spread over Ray actors (``ugotme.cluster.evaluate``), each a
``DialoguePlayer`` as the in-process run uses, so the predictions and figures are the same.
"""

from __future__ import annotations

import csv
import json
import logging
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from ugotme.runtime.engine import Engine, EngineOptions
from ugotme.runtime.errors import UGotMeError
from ugotme.runtime.bundle.manifest import LABELS

from ugotme.export.training import meld
from ugotme.metrics import F1Report, f1_report

log = logging.getLogger(__name__)

# Seconds between consecutive utterances on the evaluation clock (frame windows never overlap).
_GAP = 1.0

__all__ = ["EvalOptions", "EvalResult", "Prediction", "DialoguePlayer", "evaluate_bundle", "eval_engine_options",
           "write_predictions"]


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
    ray: Optional[str] = None  # None: this process; "auto": a local Ray runtime; else a cluster address
    actors: Optional[int] = None  # with ray: actors (default: one per CPU of the cluster)
    max_retries: int = 2  # with ray: times a dialogue is given again after its actor died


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


def eval_engine_options(opts: EvalOptions) -> EngineOptions:
    """The engine every dialogue is played through: no worker, nothing strided (offline)."""
    return EngineOptions.of(precision=opts.precision, turn_threads=opts.threads, vision_threads=opts.threads,
                         worker=False, prompt=opts.prompt, vision_stride="off")


class DialoguePlayer:
    """One engine on the bundle, opened once, playing dialogues one after another (each from a
    reset), in this process or as a cluster actor. Its clock only moves forward, so the frames of
    earlier dialogues (still in the ring) never fall in a later window."""

    def __init__(self, bundle_dir: Path, engine_opts: EngineOptions, videos_dir: Optional[Path] = None) -> None:
        self.engine = Engine.from_bundle(bundle_dir, engine_opts)
        self.videos_dir = Path(videos_dir) if videos_dir is not None else None
        self.clock = 0.0

    def run(self, dialogue: meld.Dialogue) -> list[Prediction]:
        """Every utterance of ``dialogue`` in order, each with its previous turns as context."""
        engine = self.engine
        engine.reset()
        preds = []
        for u in dialogue.utterances:
            start = self.clock
            if self.videos_dir is not None:
                frames = _clip_frames(self.videos_dir, u.key)
                for i, frame in enumerate(frames):
                    h, w = frame.shape[:2]
                    engine.push_frame(frame, start + i * 0.04, i, "bgr8", w, h)
                self.clock += 0.04 * len(frames)
            end = self.clock
            result = engine.on_turn(u.text, start, end, speaker=u.speaker)
            self.clock += _GAP
            probs = [result.probabilities[lab] for lab in LABELS]
            preds.append(Prediction(u.dialogue_id, u.utterance_id, result.emotion or "", u.emotion,
                                    result.used_faces, probs))
        return preds

    def pid(self) -> int:
        """This process's id (a cluster actor's)."""
        return os.getpid()

    def close(self) -> None:
        self.engine.close()


def _play_here(opts: EvalOptions, dialogues: list[meld.Dialogue]) -> list[Prediction]:
    total = sum(len(d) for d in dialogues)
    t0 = time.monotonic()
    player = DialoguePlayer(Path(opts.bundle_dir), eval_engine_options(opts), opts.videos_dir)
    preds: list[Prediction] = []
    try:
        for d in dialogues:
            before = len(preds) // 250
            preds += player.run(d)
            if len(preds) // 250 > before:
                log.info("%d/%d utterances (%.0f s)", len(preds), total, time.monotonic() - t0)
    finally:
        player.close()
    return preds


def evaluate_bundle(opts: EvalOptions) -> EvalResult:
    """Play every dialogue of ``opts.split`` through the engine; per-class and weighted F1. With
    ``opts.ray`` the dialogues are spread over Ray actors (ugotme.cluster); the figures are the same."""
    from ugotme.runtime.bundle.manifest import Manifest

    if opts.prompt not in ("training", "deployment"):
        raise UGotMeError(f"prompt {opts.prompt!r} not in ('training', 'deployment')")
    dialogues = meld.read_split(Path(opts.meld_dir), opts.split)
    if opts.limit_dialogues > 0:
        dialogues = dialogues[:opts.limit_dialogues]
    manifest = Manifest.load(Path(opts.bundle_dir))
    version, untrained = f"{manifest.bundle_name}@{manifest.bundle_version}", list(manifest.untrained_components)
    t0 = time.monotonic()
    if opts.ray is None:
        preds = _play_here(opts, dialogues)
    else:
        from ugotme.cluster.evaluate import evaluate_on_ray

        preds = evaluate_on_ray(opts, eval_engine_options(opts), dialogues)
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
            "graph_precisions": result.precisions, "ray": opts.ray,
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
