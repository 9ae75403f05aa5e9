"""`ugotme export`: build a bundle folder (graphs, tokenizer, manifest) from one weight source.

Parses the flags into ``ExportOptions``, calls ``build_bundle`` and prints a one-screen summary.
torch is imported inside ``run`` only, so ``ugotme --help`` and torch-free subcommands stay light.
Exit codes: 0 bundle written; 1 the export failed (a parity gate or a step); 2 bad options or
inputs (existing output folder, missing/corrupt checkpoint, non-matching text-encoder folder).
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from ugotme import cli_args

log = logging.getLogger(__name__)

VARIANTS = ("reference", "masked")
PADDINGS = ("exact", "dynamic")
FORMATS = ("auto", "ugotme", "reference")


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    p = sub.add_parser(
        "export", help="export VL2E + MTCNN to a bundle folder of ONNX graphs (needs the export extra)",
        description="Write a bundle (ONNX graphs, tokenizer.json, manifest.json) that the torch-free "
                    "runtime serves. Every graph is checked against its PyTorch module at export "
                    "(parity gates, recorded in the manifest). Give exactly one weight source.",
        epilog="A reference-format (paper code) checkpoint is accepted in three forms: the training file "
               "torch.save({'opt': cfg, 'model': state_dict, 'optimizer': ...}) (read without omegaconf and "
               "without running its pickled objects), {'model': state_dict}, or the bare state_dict. "
               "Example: ugotme export --checkpoint vle_model.pth --text-encoder sup-simcse-roberta-large/ "
               "--out bundles/paper --int8",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="bundle folder to create (must not exist)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--default", action="store_true",
                     help="the default bundle: real MTCNN and all-MiniLM-L6-v2 weights; face encoder and "
                          "fusion untrained unless trained default weights ship with the package")
    src.add_argument("--paper-size", action="store_true",
                     help="the paper's sizes (RoBERTa-large-shaped text encoder, MELD-trained BPE "
                          "tokenizer), random weights, marked untrained: for latency work only")
    src.add_argument("--checkpoint", type=cli_args.existing_file, metavar="CKPT",
                     help="a trained VL2E checkpoint (ours, or the paper's reference format)")
    p.add_argument("--format", dest="fmt", choices=FORMATS, default="auto",
                   help="checkpoint format; 'reference' files need --text-encoder")
    p.add_argument("--text-encoder", type=cli_args.existing_dir, metavar="DIR",
                   help="local Hugging Face folder of the text encoder (config.json and tokenizer files); "
                        "required for reference checkpoints and for our checkpoints not on MiniLM")
    p.add_argument("--face-encoder-weights", type=cli_args.existing_file, metavar="FILE",
                   help="InceptionResnetV1 state dict (e.g. facenet-pytorch's VGGFace2 file) replacing the "
                        "source's face encoder")
    p.add_argument("--trust-pickle", action="store_true",
                   help="unpickle in full a checkpoint that holds Python objects outside its opt/optimizer "
                        "parts (the paper's training files never need this): only for files you trust, it "
                        "can run code")
    p.add_argument("--neutral-norm", choices=("on", "off"), default=None,
                   help="reference checkpoints: whether it was trained with the paper's "
                        "train.vfeat_neutral_norm (faces minus the neutral face, uint8); default: what the "
                        "file's opt says (required when the file has no opt)")
    p.add_argument("--variant", choices=VARIANTS, default=None,
                   help="fusion variant: 'reference' reproduces the paper's logits (padding-dependent), "
                        "'masked' uses key-padding masks (exact at any length, faster); default: the "
                        "source's own")
    p.add_argument("--padding", choices=PADDINGS, default=None,
                   help="'exact' pads to 256 tokens / 100 frames (reference numbers, slowest); 'dynamic' "
                        "uses real lengths (for the reference variant only if it passes an agreement "
                        "gate against exact); default: exact for reference, dynamic for masked")
    p.add_argument("--int8", action="store_true",
                   help="also build int8 graphs (dynamic int8 text encoder/fusion, static QDQ CNNs); each "
                        "kept only if it passes its accuracy gate against fp32 (about 2-4x faster)")
    p.add_argument("--meld-dir", type=cli_args.existing_dir, metavar="DIR",
                   help="folder of MELD *_sent_emo.csv for the real-text gates (and the paper-size BPE); "
                        "default $UGOTME_MELD_DIR or ../shared/data/meld if present")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out folder")
    p.add_argument("--name", help="bundle name in the manifest (default ugotme-<source>)")
    p.add_argument("--version", default="0.1.0", help="bundle version in the manifest")
    p.set_defaults(func=run)


def options_from_args(args: argparse.Namespace):
    from ugotme.export.graphs.bundle_writer import ExportOptions

    return ExportOptions(out=args.out, default=args.default, paper_size=args.paper_size,
                         checkpoint=args.checkpoint, fmt=args.fmt, text_encoder_dir=args.text_encoder,
                         face_encoder_weights=args.face_encoder_weights, int8=args.int8,
                         trust_pickle=args.trust_pickle, variant=args.variant, padding=args.padding,
                         overwrite=args.overwrite, name=args.name, version=args.version,
                         meld_dir=args.meld_dir,
                         neutral_norm=None if args.neutral_norm is None else args.neutral_norm == "on")


def run(args: argparse.Namespace) -> int:
    try:
        from ugotme.export.graphs.bundle_writer import BundleError, build_bundle
        from ugotme.export.models.checkpoint import CheckpointError
        from ugotme.export.graphs.onnx_io import ExportError
        from ugotme.export.graphs.tokenizer import TokenizerExportError
    except ImportError as exc:
        log.error("`ugotme export` needs the export extra (torch, onnx, transformers): %s", exc)
        return 2
    from ugotme.runtime.errors import UGotMeError

    t0 = time.perf_counter()
    try:
        opts = options_from_args(args)
        manifest = build_bundle(opts)
    except (BundleError, CheckpointError, TokenizerExportError) as exc:
        log.error("%s", exc)
        return 2
    except ExportError as exc:
        log.error("export failed: %s", exc)
        return 1
    except UGotMeError as exc:
        log.error("%s", exc)
        return 2
    print(summary(manifest, Path(opts.out), time.perf_counter() - t0))
    return 0


def summary(manifest, out: Path, seconds: float) -> str:
    """One screen: each graph's files (weights and self-check sample included), sizes and gates,
    the tokenizer, and the total of every file in the bundle folder."""
    lines = [f"bundle {manifest.bundle_name}@{manifest.bundle_version} -> {out} ({seconds:.0f} s)"]

    def size(rel: str) -> int:
        return (out / rel).stat().st_size if (out / rel).is_file() else 0

    for role, g in manifest.graphs.items():
        for prec, f in g.files.items():
            passed = sum(x.passed for x in f.gates)
            check = " + self-check" if f.self_check is not None else ""
            lines.append(f"  {role:13s} {prec:4s} {sum(size(r) for r in f.paths()) / 1e6:8.1f} MB  gates "
                         f"{passed}/{len(f.gates)} pass{check}  {'trained' if g.trained else 'UNTRAINED'}")
        if "int8" not in g.files and g.int8_status != "not built":
            lines.append(f"  {role:13s} int8 {g.int8_status[:90]}")
    for rel in manifest.extra_files:
        lines.append(f"  {rel:18s} {size(rel) / 1e6:8.1f} MB  {manifest.text.tokenizer_source[:70]}")
    f = manifest.fusion
    lines.append(f"  fusion: {f.variant} variant, {f.padding} padding, {f.text_tokens} tokens / {f.max_frames} "
                 f"frames" + (f", {sum(g.passed for g in f.agreement_gates)}/{len(f.agreement_gates)} "
                              "agreement gates pass" if f.agreement_gates else ""))
    failed = [f"{role}: {x.name}" for role, g in manifest.graphs.items() for fl in g.files.values()
              for x in fl.gates if not x.passed]
    total = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    lines.append(f"  total {total / 1e6:.1f} MB in {sum(1 for p in out.rglob('*') if p.is_file())} files; "
                 + ("all gates pass" if not failed else f"FAILED gates: {'; '.join(failed)}"))
    if manifest.untrained_components:
        lines.append(f"  UNTRAINED: {', '.join(manifest.untrained_components)} (marked in the manifest; "
                     "`ugotme serve` logs whether each is used for the answers)")
    return "\n".join(lines)
