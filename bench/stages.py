"""Per-stage benchmarks of our runtime (numpy + onnxruntime), one bundle at a time.

Each stage is timed on real inputs: scene frames made from the astronaut photo (``frames.py``),
faces the cascade finds in them, and real dialogue text (``dialogue.py``). Sessions are made
here with explicit thread settings (``threads`` intra-op threads, one inter-op thread, spinning
off, as the engine makes them), one per graph file, so fp32 and int8 variants sit side by side.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Optional

import numpy as np
import onnxruntime as ort

from ugotme.runtime.vision.active_speaker import TrackOptions
from ugotme.runtime.bundle.loader import check_graph
from ugotme.runtime.vision.face_encoder import FaceEncoder
from ugotme.runtime.vision.face_preprocess import FacePreprocessor, NeutralNormaliser
from ugotme.runtime.turn.fusion import Fusion, pad_faces
from ugotme.runtime.frames.decode import decode_frame
from ugotme.runtime.bundle.manifest import ROLE_FACE, ROLE_FUSION, ROLE_ONET, ROLE_PNET, ROLE_RNET, ROLE_TEXT, Manifest
from ugotme.runtime.engine import EngineOptions
from ugotme.runtime.vision.mtcnn import DetectorOptions, FaceDetector
from ugotme.runtime.turn.policy import ExpressionPolicy
from ugotme.runtime.frames.ring import FrameRing
from ugotme.runtime.bundle.sessions import SessionOptions, make_session
from ugotme.runtime.text.prompt import DialogueContext, Tokenizer, Turn, build_input_ids, pad_batch
from ugotme.runtime.text.encoder import TextEncoder
from ugotme.runtime.frames.store import FrameStore
from ugotme.runtime.vision.face_speculation import FaceSpeculation

from .dialogue import DialogueText, tokens_of_length
from .frames import SIZES, jpeg_frames
from .report import Row, latency_row
from .stats import TimingPlan, time_calls

log = logging.getLogger(__name__)

__all__ = ["StageOptions", "OrtStages", "StageInputs", "ENGINE_DETECT_MAX_SIDE"]

ENGINE_DETECT_MAX_SIDE = 640  # EngineOptions.detect_max_side's default (what the server runs)
MTCNN_ROLES = (ROLE_PNET, ROLE_RNET, ROLE_ONET)


@dataclass(frozen=True)
class StageOptions:
    threads: int = 2
    plan: TimingPlan = TimingPlan()
    text_lengths: tuple[int, ...] = (64, 128, 256)
    face_batches: tuple[int, ...] = (1, 8)
    frame_count: int = 10  # distinct scene frames per size (consecutive frames of a sway)


@dataclass
class StageInputs:
    """Inputs shared by ours and the torch baseline (so both see the same data)."""

    jpegs: dict[str, list[bytes]]  # size name -> JPEG frames
    images_bgr: dict[str, list[np.ndarray]]  # decoded frames, (H, W, 3) uint8 BGR
    faces: np.ndarray  # (N, 3, S, S) float32 neutral-normalised face crops, N >= max batch
    text: DialogueText

    @classmethod
    def build(cls, text: DialogueText, frame_count: int) -> "StageInputs":
        jpegs = {name: jpeg_frames(w, h, frame_count) for name, (w, h) in SIZES.items()}
        images = {name: [decode_frame(j, "jpeg").image for j in frames] for name, frames in jpegs.items()}
        return cls(jpegs, images, np.zeros((0, 3, 160, 160), np.float32), text)


def _cycle(items: list) -> Callable[[], object]:
    """A function returning the items in turn (so consecutive runs see different frames)."""
    state = {"i": 0}

    def nxt() -> object:
        item = items[state["i"] % len(items)]
        state["i"] += 1
        return item
    return nxt


class OrtStages:
    """Our stages over one bundle's graph files."""

    def __init__(self, bundle_dir: Path, label: str, options: StageOptions) -> None:
        self.path = Path(bundle_dir)
        self.label = label
        self.options = options
        self.manifest = Manifest.load(self.path)
        self.tokenizer = Tokenizer.from_bundle(self.path, self.manifest.text)
        self._sessions: dict[tuple[str, str], ort.InferenceSession] = {}

    def precisions(self, role: str) -> list[str]:
        return [p for p in ("fp32", "int8") if p in self.manifest.graphs[role].files]

    def session(self, role: str, precision: str) -> ort.InferenceSession:
        key = (role, precision)
        if key not in self._sessions:
            spec = self.manifest.graphs[role]
            sess = make_session(self.path / spec.files[precision].file,
                                SessionOptions(intra_op_threads=self.options.threads))
            check_graph(role, spec, sess)
            self._sessions[key] = sess
        return self._sessions[key]

    def release(self, role: Optional[str] = None) -> None:
        """Drop cached sessions (of ``role``, or all) to free their memory."""
        for key in [k for k in self._sessions if role is None or k[0] == role]:
            del self._sessions[key]

    def detector(self, precision: str = "fp32", detect_max_side: Optional[int] = None) -> FaceDetector:
        """MTCNN over the chosen precision (per graph: int8 where kept when "auto")."""
        def pick(role: str) -> str:
            return ("int8" if "int8" in self.precisions(role) else "fp32") if precision == "auto" else precision
        sess = [self.session(r, pick(r)) for r in MTCNN_ROLES]
        return FaceDetector(*sess, self.manifest.detector, DetectorOptions(detect_max_side=detect_max_side))

    # --- inputs -----------------------------------------------------------------------------------
    def face_batch(self, inputs: StageInputs, count: int) -> np.ndarray:
        """(count, 3, S, S) float32 real face deltas: the centred face of consecutive scene frames,
        cropped and neutral-normalised as the runtime does (first face = neutral)."""
        det = self.detector("fp32")
        pre = FacePreprocessor(self.manifest.face)
        crops = []
        frames = inputs.images_bgr["1280x720"]
        for i in range(count):
            image = frames[i % len(frames)]
            faces = det.detect(image, "BGR")
            if not faces:
                raise RuntimeError("the benchmark scene has no detectable face (check the MTCNN graphs)")
            centre = min(faces, key=lambda f: abs((f.box[0] + f.box[2]) / 2 - image.shape[1] / 2))
            crops.append(pre.preprocess(image, centre.box, "BGR"))
        return NeutralNormaliser(self.manifest.face).apply(np.stack(crops))

    def prompt_ids(self, text: DialogueText) -> np.ndarray:
        """(T,) int64 ids of a real turn with a full context (the deployment prompt)."""
        dialogue = text.long_dialogue(self.manifest.text.context_turns + 1)
        ctx = DialogueContext(self.manifest.text.context_turns)
        for utt in dialogue[:-1]:
            ctx.add(Turn(utt))
        return build_input_ids(self.tokenizer, ctx.turns, Turn(dialogue[-1]),
                               self.manifest.text.deployment_prompt, self.manifest.text)

    # --- rows -------------------------------------------------------------------------------------
    def rows(self, inputs: StageInputs) -> Iterator[Row]:
        """Every stage row of this bundle (generator: rows come as they are measured)."""
        plan = self.options.plan
        m = self.manifest
        for name, frames in inputs.jpegs.items():
            nxt = _cycle(frames)
            yield latency_row(f"jpeg_decode {name}", "stage", time_calls(lambda: decode_frame(nxt(), "jpeg"),
                                                                          plan.scaled(3)),
                              self.label, "cv2.imdecode via runtime.frames.decode.decode_frame")
        det = self.detector("fp32")
        for name, images in inputs.images_bgr.items():
            nxt = _cycle(images)
            yield latency_row(f"mtcnn {name} ours fp32", "stage", time_calls(lambda: det.detect(nxt(), "BGR"), plan),
                              self.label, f"full resolution, {self.options.threads} threads")
        has_int8 = any("int8" in self.precisions(r) for r in MTCNN_ROLES)
        engine_det = self.detector("auto", ENGINE_DETECT_MAX_SIDE)
        nxt = _cycle(inputs.images_bgr["1280x720"])
        yield latency_row("mtcnn 1280x720 ours engine setting", "stage",
                          time_calls(lambda: engine_det.detect(nxt(), "BGR"), plan), self.label,
                          f"detect_max_side {ENGINE_DETECT_MAX_SIDE}, precision auto"
                          f"{' (int8 R/O-Net where kept)' if has_int8 else ''}")
        for role in MTCNN_ROLES:
            self.release(role)

        for precision in self.precisions(ROLE_FACE):
            enc = FaceEncoder(self.session(ROLE_FACE, precision), m.graphs[ROLE_FACE], max_batch=64)
            for b in self.options.face_batches:
                batch = np.ascontiguousarray(inputs.faces[:b])
                samples = time_calls(lambda: enc.encode(batch), plan)
                yield latency_row(f"face_encoder b{b} {precision} per face", "stage",
                                  [s / b for s in samples], self.label,
                                  f"batch of {b} real face deltas; ms per face", batch=b)
        self.release(ROLE_FACE)
        yield from self.vision_per_frame_rows(inputs)

        for precision in self.precisions(ROLE_TEXT):
            enc_t = TextEncoder(self.session(ROLE_TEXT, precision), m.graphs[ROLE_TEXT], m.text)
            for t in self.options.text_lengths:
                if t > m.text.max_tokens:
                    continue
                ids = tokens_of_length(self.tokenizer, inputs.text, t)
                mask = np.ones_like(ids)
                yield latency_row(f"text_encoder {t} tok {precision}", "stage",
                                  time_calls(lambda: enc_t.encode(ids, mask), plan), self.label,
                                  "batch 1, real text", tokens=t)
        yield from self._turn_path_rows(inputs)

    def vision_per_frame_rows(self, inputs: StageInputs, batch: int = 8) -> Iterator[Row]:
        """The vision worker's work per 1280x720 frame, run by the worker's own code
        (``FaceSpeculation.process`` + ``flush`` over a frame ring) on ONE thread:
        decode, cascade at ``detect_max_side`` 640 (auto precision), speaker track, crop, neutral
        delta, face encoder (auto precision) in batches of ``batch``; once with every frame
        detected whole, once with the engine's focus detection (``focus_every``, ``focus_refine``). 25 FPS needs
        <= 40 ms per frame on the worker's one core."""
        one = OrtStages(self.path, self.label, StageOptions(threads=1, plan=self.options.plan))
        det = one.detector("auto", ENGINE_DETECT_MAX_SIDE)
        m = self.manifest
        face_prec = "int8" if "int8" in self.precisions(ROLE_FACE) else "fp32"
        enc = FaceEncoder(one.session(ROLE_FACE, face_prec), m.graphs[ROLE_FACE], max_batch=batch)
        frames = inputs.jpegs["1280x720"]
        engine = EngineOptions()
        every, refine = engine.vision.focus_every, engine.vision.focus_refine
        for focus in (0, every):
            ring = FrameRing(capacity=4 * batch)
            store = FrameStore(ring, det, FacePreprocessor(m.face), enc, TrackOptions.from_config(m.face),
                               NeutralNormaliser(m.face))
            spec = FaceSpeculation(store, focus_every=focus, refine=refine)
            state = {"i": 0}

            def group() -> None:
                for _ in range(batch):
                    i = state["i"]
                    state["i"] += 1
                    ring.push(frames[i % len(frames)], i / 25.0, i)
                    refs, _ = ring.refs_since(i)
                    if spec.process(refs[0]).pick is None:
                        raise RuntimeError("no speaker face in a benchmark frame")
                spec.flush()

            plan = self.options.plan
            samples = time_calls(group, TimingPlan(plan.warmup, max(plan.min_runs, plan.runs // 4),
                                                   plan.min_runs, plan.max_seconds))
            focused = spec.counters.frames_focused / max(1, state["i"])
            how = (f"focus: speaker {'refined on its last box' if refine else 'region'}, whole frame every "
                   f"{focus}th ({focused:.0%} focused)" if focus
                   else "every frame detected whole")
            yield latency_row(f"vision worker per frame, {'focus' if focus else 'whole frames'} (1 thread)",
                              "stage", [s / batch for s in samples], self.label,
                              f"decode + MTCNN at {ENGINE_DETECT_MAX_SIDE} px (auto precision), {how} + track + "
                              f"crop + {face_prec} face encoder in batches of {batch}; 25 FPS needs <= 40 ms",
                              batch=batch, focus_every=focus)

    def _turn_path_rows(self, inputs: StageInputs) -> Iterator[Row]:
        plan = self.options.plan
        m = self.manifest
        dialogue = inputs.text.long_dialogue(m.text.context_turns + 1)
        ctx = [Turn(u) for u in dialogue[:-1]][-m.text.context_turns:]
        current = Turn(dialogue[-1])
        yield latency_row("tokenize prompt", "stage",
                          time_calls(lambda: build_input_ids(self.tokenizer, ctx, current,
                                                             m.text.deployment_prompt, m.text), plan.scaled(5)),
                          self.label, f"{len(ctx)} context turns, deployment prompt")
        ids = self.prompt_ids(inputs.text)
        pad_to = min(m.text.max_tokens, m.fusion.text_tokens) if m.fusion.padding == "exact" else None
        ids2, mask2 = pad_batch([ids[-min(m.text.max_tokens, m.fusion.text_tokens):]], pad_to, m.text.pad_id)
        states = TextEncoder(self.session(ROLE_TEXT, "fp32"), m.graphs[ROLE_TEXT], m.text).encode(ids2, mask2)
        self.release(ROLE_TEXT)
        face_enc = FaceEncoder(self.session(ROLE_FACE, "fp32"), m.graphs[ROLE_FACE], max_batch=16)
        frames = min(m.fusion.max_frames, m.face.max_frames)
        emb = face_enc.encode(np.ascontiguousarray(inputs.faces[np.arange(frames) % len(inputs.faces)]))
        self.release(ROLE_FACE)
        face_emb, face_mask = pad_faces(emb, m.fusion)
        for precision in self.precisions(ROLE_FUSION):
            fusion = Fusion(self.session(ROLE_FUSION, precision), m.graphs[ROLE_FUSION], m.fusion)
            yield latency_row(f"fusion {precision}", "stage",
                              time_calls(lambda: fusion.logits(states, mask2, face_emb, face_mask), plan),
                              self.label, f"{m.fusion.variant} variant, {m.fusion.padding} padding: "
                              f"T={ids2.shape[1]} tokens (real prompt {len(ids)}), F={face_emb.shape[1]} "
                              f"face slots", tokens=int(ids2.shape[1]), frames=int(face_emb.shape[1]))
        self.release(ROLE_FUSION)
        policy = ExpressionPolicy(seed=0)
        yield latency_row("policy", "stage", time_calls(lambda: policy.choose("joy"), plan.scaled(20)),
                          self.label, "parallel empathy table lookup")
