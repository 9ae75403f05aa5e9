"""The bundle manifest: the one contract between the exporter and the runtime.

Everything the runtime needs to know about a bundle lives here as data: every graph's input and
output names, dtypes and symbolic shapes, the preprocessing constants, the label order, the prompt
templates, the context limits, per-file sha256 hashes, exporter versions and the parity/accuracy
gates measured at export. The exporter imports these dataclasses and writes ``manifest.json``; the
runtime reads it back and never retypes a name or a constant.

``GRAPH_SIGNATURES`` declares, once, what each graph role looks like. The exporter exports with
exactly those names; the runtime checks each ONNX file against the manifest (``bundle.py``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Union

from ugotme.strict_json import Rules, decode

from ugotme.runtime.errors import ManifestError

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
MANIFEST_NAME = "manifest.json"
MANIFEST_RULES = Rules(finite=False)  # a gate's measured value may be inf or NaN

# Label order as in the reference training code (DESIGN.md section 2).
LABELS: tuple[str, ...] = ("neutral", "surprise", "fear", "sadness", "joy", "disgust", "anger")

ROLE_PNET = "mtcnn_pnet"
ROLE_RNET = "mtcnn_rnet"
ROLE_ONET = "mtcnn_onet"
ROLE_FACE = "face_encoder"
ROLE_TEXT = "text_encoder"
ROLE_FUSION = "fusion"
# exporter_versions key of a default bundle: the sha256 of the shipped default weights it was
# built from (the demo rebuilds its cached default bundle when the package ships other weights)
DEFAULT_WEIGHTS_KEY = "default_weights_sha256"
# where the shipped default weights lie inside the ugotme.export package (the demo locates them
# without importing the exporter, which needs torch)
DEFAULT_WEIGHTS_RELPATH = "default_weights/vl2e_default.pt"
GRAPH_ROLES: tuple[str, ...] = (ROLE_PNET, ROLE_RNET, ROLE_ONET, ROLE_FACE, ROLE_TEXT, ROLE_FUSION)

PRECISIONS: tuple[str, ...] = ("fp32", "int8")
# TextConfig.pad_states: "shared" = every pad position of a row gets the same hidden state in every
# kept precision (measured at export against the padded run; RoBERTa: pads take position padding_idx
# and are masked as keys), so the runtime runs a padded row as its real tokens plus one pad;
# "positional" = pad states differ by position (BERT's absolute positions) or were not measured.
PAD_STATES_SHARED = "shared"
PAD_STATES_POSITIONAL = "positional"
PAD_STATES: tuple[str, ...] = (PAD_STATES_SHARED, PAD_STATES_POSITIONAL)
# Neutral normalisation modes (FacePreprocess.neutral_normalisation):
#   "delta_first_face": the encoder sees scaled(face) - scaled(neutral), a float delta in [-2, 2];
#   "uint8_wrap_delta_first_face": it sees scaled((face - neutral) mod 256), the uint8 subtraction
#       of the paper's training code (numpy wraps it), in the crop's pixel range;
#   "none": faces as they are.
# The neutral is a registered neutral face of the known person, else the sequence's first face.
NEUTRAL_MODES: tuple[str, ...] = ("delta_first_face", "uint8_wrap_delta_first_face", "none")
# Crop resize rules (FacePreprocess.interpolation): one cv2 filter, or "area_down_cubic_up" (the
# paper's training code: INTER_AREA when the crop is taller than crop_size, INTER_CUBIC otherwise).
INTERPOLATION_NAMES: tuple[str, ...] = ("area", "linear", "bilinear", "cubic", "nearest", "lanczos",
                                        "area_down_cubic_up")
DTYPES: tuple[str, ...] = ("float32", "int64")


@dataclass(frozen=True)
class TensorSpec:
    """One graph input or output. ``shape`` entries are ints (fixed) or strings (symbolic axes)."""

    name: str
    dtype: str
    shape: tuple[Union[int, str], ...]

    def __post_init__(self) -> None:
        if self.dtype not in DTYPES:
            raise ManifestError(f"tensor {self.name!r}: dtype {self.dtype!r} not in {DTYPES}")


@dataclass(frozen=True)
class GraphSignature:
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]


def _t(name: str, dtype: str, *shape: Union[int, str]) -> TensorSpec:
    return TensorSpec(name, dtype, tuple(shape))


def graph_signature(role: str, *, text_hidden: int = 0, face_dim: int = 512,
                    text_tokens: Union[int, str] = "tokens",
                    face_frames: Union[int, str] = "frames") -> GraphSignature:
    """The declared inputs/outputs of one graph role.

    Shapes and layouts (also the docstring of each runtime wrapper):
      mtcnn_pnet: image (1, 3, H, W) float32 RGB, (x - 127.5) / 128 -> reg (1, 4, h, w), prob (1, 2, h, w)
      mtcnn_rnet: crops (N, 3, 24, 24) -> reg (N, 4), prob (N, 2)
      mtcnn_onet: crops (N, 3, 48, 48) -> reg (N, 4), landmarks (N, 10), prob (N, 2)
      face_encoder: faces (N, 3, 160, 160) float32 (see FacePreprocess) -> embeddings (N, 512)
      text_encoder: input_ids, attention_mask (B, T) int64 -> hidden_states (B, T, H) float32
      fusion: text_states (B, T, H), text_mask (B, T) int64, face_embeddings (B, F, 512),
              face_mask (B, F) int64 -> logits (B, 7)
    """
    if role == ROLE_PNET:
        return GraphSignature(
            (_t("image", "float32", 1, 3, "height", "width"),),
            (_t("reg", "float32", 1, 4, "out_height", "out_width"),
             _t("prob", "float32", 1, 2, "out_height", "out_width")))
    if role == ROLE_RNET:
        return GraphSignature(
            (_t("crops", "float32", "boxes", 3, 24, 24),),
            (_t("reg", "float32", "boxes", 4), _t("prob", "float32", "boxes", 2)))
    if role == ROLE_ONET:
        return GraphSignature(
            (_t("crops", "float32", "boxes", 3, 48, 48),),
            (_t("reg", "float32", "boxes", 4), _t("landmarks", "float32", "boxes", 10),
             _t("prob", "float32", "boxes", 2)))
    if role == ROLE_FACE:
        return GraphSignature(
            (_t("faces", "float32", "faces", 3, 160, 160),),
            (_t("embeddings", "float32", "faces", face_dim),))
    if role == ROLE_TEXT:
        return GraphSignature(
            (_t("input_ids", "int64", "batch", text_tokens),
             _t("attention_mask", "int64", "batch", text_tokens)),
            (_t("hidden_states", "float32", "batch", text_tokens, text_hidden),))
    if role == ROLE_FUSION:
        return GraphSignature(
            (_t("text_states", "float32", "batch", text_tokens, text_hidden),
             _t("text_mask", "int64", "batch", text_tokens),
             _t("face_embeddings", "float32", "batch", face_frames, face_dim),
             _t("face_mask", "int64", "batch", face_frames)),
            (_t("logits", "float32", "batch", len(LABELS)),))
    raise ManifestError(f"unknown graph role {role!r}; known: {GRAPH_ROLES}")


@dataclass
class GateRecord:
    """One parity or accuracy check measured at export (``value`` compared with ``threshold``)."""

    name: str  # what was compared, e.g. "astronaut: onnx fp32 vs torch"
    metric: str  # "max_abs_diff" | "argmax_agreement" | "cosine_min" | ...
    value: float
    threshold: float
    higher_is_better: bool = False
    passed: bool = False
    inputs: str = ""  # what the inputs were (random / real data and its source)


@dataclass
class SelfCheck:
    """A small sample of an int8 graph's gate inputs and the fp32 graph's outputs on them, rerun by
    the runtime when it opens the graph: int8 kernels differ by CPU (``runtime/bundle/cpu.py``), so a gate
    passed on the exporting CPU says nothing of another. ``gates``: the export gates' metrics and
    thresholds, with the values measured on ``Manifest.export_cpu``."""

    file: str  # .npz beside the graph: arrays "input/<name>" (the feeds) and "fp32/<output>"
    sha256: str
    output: str  # the output compared
    gates: list[GateRecord] = field(default_factory=list)


@dataclass
class CpuRecord:
    """The CPU a bundle's gates ran on (``runtime.bundle.cpu.CpuInfo.record``)."""

    model: str
    int8_kernel: str  # runtime.bundle.cpu.Int8Kernel value, e.g. "avx512_vnni", "avx2"
    flags: list[str] = field(default_factory=list)  # the ISA flags of runtime.bundle.cpu.ISA_FLAGS it has
    cores: int = 0


@dataclass
class GraphFile:
    """One graph file; large graphs keep their weights in ``data_file`` (ONNX external data, beside
    the graph), which onnxruntime maps instead of copying, so a session holds one copy of them."""

    file: str
    sha256: str
    size_bytes: int
    precision: str  # "fp32" | "int8"
    quantization: str = ""  # "" | "dynamic-per-channel" | "static-qdq"
    gates: list[GateRecord] = field(default_factory=list)
    data_file: str = ""  # the weights file named inside ``file``; "" when they are embedded
    data_sha256: str = ""
    data_size_bytes: int = 0
    self_check: Optional[SelfCheck] = None  # int8 files: the sample rerun at load (older bundles: none)

    def paths(self) -> dict[str, str]:
        """The files this graph is made of (relative path -> sha256), its self-check sample included."""
        out = {self.file: self.sha256}
        if self.data_file:
            out[self.data_file] = self.data_sha256
        if self.self_check is not None:
            out[self.self_check.file] = self.self_check.sha256
        return out


@dataclass
class GraphSpec:
    """One exported graph and its precision variants."""

    inputs: list[TensorSpec]
    outputs: list[TensorSpec]
    files: dict[str, GraphFile]  # precision -> file
    trained: bool
    weights_source: str  # where the weights came from, in words
    int8_status: str = "not built"  # "kept" | "not built" | "rejected: <why>"
    notes: str = ""

    @property
    def input_names(self) -> list[str]:
        return [t.name for t in self.inputs]

    @property
    def output_names(self) -> list[str]:
        return [t.name for t in self.outputs]


@dataclass
class DetectorConfig:
    """MTCNN cascade constants (facenet-pytorch defaults)."""

    min_face_size: int = 20
    thresholds: tuple[float, float, float] = (0.6, 0.7, 0.7)
    scale_factor: float = 0.709
    channel_order: str = "RGB"
    pixel_offset: float = 127.5
    pixel_scale: float = 0.0078125  # (x - offset) * scale
    pnet_stride: int = 2
    pnet_cell_size: int = 12
    nms_pnet_scale: float = 0.5
    nms_pnet_all: float = 0.7
    nms_rnet: float = 0.7
    nms_onet: float = 0.7  # "Min" overlap as in facenet-pytorch


@dataclass
class FacePreprocess:
    """How a detected face becomes a face-encoder input (training, export and runtime alike)."""

    crop_size: int = 160
    margin: int = 0  # margin in pixels of the output crop, as facenet-pytorch extract_face (default 0)
    interpolation: str = "area"  # resize of the box crop: one of INTERPOLATION_NAMES
    channel_order: str = "RGB"  # the order the face encoder sees ("BGR": the paper's training code)
    pixel_offset: float = 127.5
    pixel_scale: float = 0.0078125  # (x - offset) * scale: [-1, 1) as InceptionResnetV1 was trained
    neutral_normalisation: str = "delta_first_face"  # one of NEUTRAL_MODES
    max_frames: int = 100
    min_confidence: float = 0.9  # active-speaker candidates
    min_size: int = 40  # pixels, shorter box side


@dataclass
class PromptTemplate:
    """Token layout of one text input (the reference's SPCL-style prompt).

    ids = [bos] + ctx_1 + ... + ctx_k + query_prefix + current + suffix ; each turn is tokenised
    alone with its special tokens and its leading bos dropped (so it ends in eos). Then left
    truncation to ``TextConfig.max_tokens``.
    """

    turn: str  # e.g. "{speaker}:{text}" (training) or "{text}" (deployment)
    query_prefix: str  # "For utterance:"
    suffix: str  # "{speaker} feels {mask}" (training) or "speaker feels {mask}" (deployment)


@dataclass
class TextConfig:
    tokenizer_file: str
    tokenizer_source: str  # what the tokenizer is, in words
    max_tokens: int
    truncation_side: str  # "left" as in the reference
    pad_id: int
    bos_id: int
    eos_id: int
    mask_token: str
    mask_id: int
    hidden_size: int
    context_turns: int = 8
    pad_states: str = PAD_STATES_POSITIONAL  # PAD_STATES; older bundles: not measured
    # Applied in order to every turn's text before the prompt is built (training, eval and runtime
    # alike: runtime.text.prompt.build_input_ids); [] = the text as given. Reference exports record the
    # paper's data code (export/models/reference_preprocess.py), our checkpoints what their training used.
    text_replacements: list[tuple[str, str]] = field(default_factory=list)
    training_prompt: PromptTemplate = field(default_factory=lambda: PromptTemplate(
        "{speaker}:{text}", "For utterance:", "{speaker} feels {mask}"))
    deployment_prompt: PromptTemplate = field(default_factory=lambda: PromptTemplate(
        "{text}", "For utterance:", "speaker feels {mask}"))


@dataclass
class FusionConfig:
    variant: str  # "reference" (no key-padding mask: logits depend on padding) | "masked"
    padding: str  # "exact" (pad to text_tokens / max_frames) | "dynamic" (real lengths)
    text_tokens: int  # fixed token count in exact mode, upper bound in dynamic mode
    max_frames: int
    hidden_size: int = 768
    agreement_gates: list[GateRecord] = field(default_factory=list)  # dynamic vs exact, if used


@dataclass
class Manifest:
    bundle_name: str
    bundle_version: str
    created_utc: str
    exporter_versions: dict[str, str]
    labels: list[str]
    graphs: dict[str, GraphSpec]
    detector: DetectorConfig
    face: FacePreprocess
    text: TextConfig
    fusion: FusionConfig
    extra_files: dict[str, str] = field(default_factory=dict)  # relative path -> sha256
    description: str = ""
    export_cpu: Optional[CpuRecord] = None  # where the export gates ran (older bundles: not recorded)
    format_version: int = FORMAT_VERSION

    @property
    def untrained_components(self) -> list[str]:
        return [role for role, g in self.graphs.items() if not g.trained]

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=False)

    def write(self, bundle_dir: Path) -> Path:
        path = Path(bundle_dir) / MANIFEST_NAME
        path.write_text(self.to_json() + "\n", encoding="utf-8")
        return path

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "Manifest":
        version = data.get("format_version")
        if version != FORMAT_VERSION:
            raise ManifestError(
                f"manifest format_version {version!r} is not supported (this runtime reads {FORMAT_VERSION})")
        manifest = decode(cls, data, "manifest", ManifestError, MANIFEST_RULES)
        manifest.validate()
        return manifest

    @classmethod
    def load(cls, bundle_dir: Path) -> "Manifest":
        path = Path(bundle_dir) / MANIFEST_NAME
        if not path.is_file():
            raise ManifestError(f"{path}: no manifest (is {bundle_dir} a bundle folder?)")
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ManifestError(f"{path}: not valid JSON: {exc}") from exc
        if not isinstance(data, dict):
            raise ManifestError(f"{path}: top level must be an object")
        return cls.from_dict(data)

    def validate(self) -> None:
        """Internal consistency: roles, labels, precisions, declared signatures."""
        if tuple(self.labels) != LABELS:
            raise ManifestError(f"labels {self.labels} differ from the runtime's {list(LABELS)}")
        missing = [r for r in GRAPH_ROLES if r not in self.graphs]
        unknown = [r for r in self.graphs if r not in GRAPH_ROLES]
        if missing or unknown:
            raise ManifestError(f"graphs: missing roles {missing}, unknown roles {unknown}")
        for role, g in self.graphs.items():
            if "fp32" not in g.files:
                raise ManifestError(f"graph {role}: no fp32 file")
            for prec, f in g.files.items():
                if prec not in PRECISIONS or f.precision != prec:
                    raise ManifestError(f"graph {role}: bad precision entry {prec!r}/{f.precision!r}")
                for rel in f.paths():
                    if Path(rel).is_absolute() or ".." in Path(rel).parts:
                        raise ManifestError(f"graph {role}: file {rel!r} must be inside the bundle")
                if f.data_file and Path(f.data_file).parent != Path(f.file).parent:
                    raise ManifestError(f"graph {role}: weights file {f.data_file!r} must be beside {f.file!r}")
        if self.text.truncation_side not in ("left", "right"):
            raise ManifestError(f"text.truncation_side {self.text.truncation_side!r}")
        if self.fusion.variant not in ("reference", "masked"):
            raise ManifestError(f"fusion.variant {self.fusion.variant!r}")
        if self.fusion.padding not in ("exact", "dynamic"):
            raise ManifestError(f"fusion.padding {self.fusion.padding!r}")
        if self.face.neutral_normalisation not in NEUTRAL_MODES:
            raise ManifestError(f"face.neutral_normalisation {self.face.neutral_normalisation!r} not in "
                                f"{NEUTRAL_MODES}")
        if self.face.interpolation not in INTERPOLATION_NAMES:
            raise ManifestError(f"face.interpolation {self.face.interpolation!r} not in {INTERPOLATION_NAMES}")
        if self.text.pad_states not in PAD_STATES:
            raise ManifestError(f"text.pad_states {self.text.pad_states!r} not in {PAD_STATES}")
        for pair in self.text.text_replacements:
            if not pair[0]:
                raise ManifestError(f"text.text_replacements: empty search string in {pair!r}")

    def all_files(self) -> dict[str, str]:
        """Every file of the bundle (relative path -> sha256), graphs and extras."""
        out = dict(self.extra_files)
        for g in self.graphs.values():
            for f in g.files.values():
                out.update(f.paths())
        return out


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def verify_hashes(manifest: Manifest, bundle_dir: Path) -> None:
    """Raise ManifestError naming every file that is missing or whose sha256 differs."""
    problems = []
    for rel, expected in sorted(manifest.all_files().items()):
        path = Path(bundle_dir) / rel
        if not path.is_file():
            problems.append(f"{rel}: missing")
            continue
        actual = sha256_file(path)
        if actual != expected:
            problems.append(f"{rel}: sha256 {actual[:12]}... != manifest {expected[:12]}...")
    if problems:
        raise ManifestError(f"bundle {bundle_dir} does not match its manifest: " + "; ".join(problems))
