"""CLI: ``ugotme train``, ``ugotme extract-faces``, ``ugotme eval``.

Each parses its arguments into an options dataclass and calls the library; torch is imported only
inside ``train`` (``eval`` and ``extract-faces`` run on the torch-free runtime).
"""

from __future__ import annotations

import argparse
import logging
import shlex
import sys
from pathlib import Path

from ugotme import cli_args

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    _register_train(sub)
    _register_extract(sub)
    _register_eval(sub)
    _register_pack(sub)
    _register_calibrate(sub)


# --- train -------------------------------------------------------------------------------------

def _register_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train", help="train VL2E on MELD (paper recipe or a CPU-sized run)",
        description="Train VL2E on MELD transcripts (and face sequences from extract-faces). The best "
                    "dev weighted-F1 model is written to --out in our checkpoint format; a training "
                    "state <out>.state.pt after each epoch makes the run resumable (--resume). "
                    "Preset 'paper' is the reference recipe (GPU-sized: all 415 M parameters at lr "
                    "4e-7, 20 epochs); 'cpu' freezes the text encoder below its top layers (cached "
                    "once), uses a narrow fusion head and bfloat16 autocast. Explicit flags override "
                    "the preset.")
    p.add_argument("--meld", required=True, type=cli_args.existing_dir, help="folder with {train,dev}_sent_emo.csv")
    p.add_argument("--text-encoder", required=True, type=cli_args.existing_dir,
                   help="local Hugging Face model folder of the text encoder (e.g. MiniLM)")
    p.add_argument("--out", required=True, type=Path, help="checkpoint file to write (best dev model)")
    p.add_argument("--faces", type=cli_args.existing_dir, default=None,
                   help="face sequences from `ugotme extract-faces`, one folder per split: "
                        "DIR/train/dia{D}_utt{U}.npz and DIR/dev/... (MELD clip names repeat across "
                        "splits); without: text only (face mask 0)")
    p.add_argument("--preset", choices=["paper", "cpu"], default="cpu",
                   help="paper: the paper's training settings (20 epochs, AdamW lr 4e-7); cpu: 3 epochs "
                        "with higher learning rates, for 2 cores")
    p.add_argument("--epochs", type=cli_args.positive_int, help="default: the --preset's value")
    p.add_argument("--batch-size", type=cli_args.positive_int, help="default: the --preset's value")
    p.add_argument("--accumulation", type=cli_args.positive_int, help="gradient accumulation steps")
    p.add_argument("--lr", type=cli_args.positive_float, help="learning rate of the pretrained parameters")
    p.add_argument("--lr-new", type=cli_args.positive_float, help="learning rate of the new (fusion) layers")
    p.add_argument("--weight-decay", type=cli_args.non_negative_float, help="default: the --preset's value")
    p.add_argument("--warmup", type=cli_args.non_negative_float, help="warm-up fraction of the optimizer steps")
    p.add_argument("--grad-clip", type=cli_args.positive_float, help="default: the --preset's value")
    p.add_argument("--seed", type=int, default=42)
    p.add_argument("--train-text-layers", type=cli_args.non_negative_int,
                   help="train only the top N text-encoder layers (the rest is frozen and its states "
                        "cached once); -1 trains all (no cache, much slower on CPU)")
    p.add_argument("--train-face-encoder", action=argparse.BooleanOptionalAction, default=None)
    p.add_argument("--variant", choices=["reference", "masked"],
                   help="reference: padding-dependent as the paper's code (needs --padding exact); "
                        "masked: key-padding masks everywhere, dynamic lengths are exact")
    p.add_argument("--padding", choices=["dynamic", "exact"])
    p.add_argument("--hidden", type=cli_args.positive_int, help="fusion width")
    p.add_argument("--heads", type=cli_args.positive_int, help="default: the --preset's value")
    p.add_argument("--ffn", type=cli_args.positive_int, help="default: the --preset's value")
    p.add_argument("--vision-layers", type=cli_args.non_negative_int, help="default: the --preset's value")
    p.add_argument("--cross-layers", type=cli_args.non_negative_int, help="default: the --preset's value")
    p.add_argument("--dropout", type=cli_args.non_negative_float, help="default: the --preset's value")
    p.add_argument("--max-tokens", type=cli_args.positive_int, help="default: the --preset's value")
    p.add_argument("--context-turns", type=cli_args.non_negative_int, help="default: the --preset's value")
    p.add_argument("--average-last", type=cli_args.non_negative_int,
                   help="after the last epoch, also evaluate the mean of the weights at the ends of "
                        "the last N epochs and keep it when its dev weighted-F1 is the best; 0: off "
                        "(preset cpu: 2)")
    p.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=None,
                   help="bfloat16 autocast (fast on CPUs with AMX/AVX512-BF16; fp32 master weights)")
    p.add_argument("--limit-dialogues", type=cli_args.non_negative_int, default=0,
                   help="use only the first N dialogues of each split (smoke runs, tests)")
    p.add_argument("--threads", type=cli_args.positive_int, default=2,
                   help="torch threads (on a 2-core machine shared with other jobs, 1 is faster)")
    p.add_argument("--log-every", type=cli_args.positive_int, default=50, help="optimizer steps between progress lines")
    p.add_argument("--resume", action="store_true", help="continue from <out>.state.pt")
    p.add_argument("--stop-after-epochs", type=cli_args.non_negative_int, default=0,
                   help="stop after N epochs of this invocation (continue later with --resume)")
    p.set_defaults(func=_run_train)


def _command_line() -> str:
    """The shell command that started this process, when it is the ``ugotme`` console script."""
    if Path(sys.argv[0]).name in ("ugotme", "__main__.py"):
        return shlex.join(["ugotme", *sys.argv[1:]])
    return ""


def _run_train(args: argparse.Namespace) -> int:
    from ugotme.runtime.errors import UGotMeError

    from ugotme.export.training.train import options_for_preset, train

    overrides = {k: getattr(args, k) for k in (
        "epochs", "batch_size", "accumulation", "lr", "lr_new", "weight_decay", "warmup", "grad_clip",
        "train_text_layers", "train_face_encoder", "variant", "padding", "hidden", "heads", "ffn",
        "vision_layers", "cross_layers", "dropout", "max_tokens", "context_turns", "bf16", "average_last")}
    try:
        opts = options_for_preset(
            args.preset, meld_dir=str(args.meld), text_encoder_dir=str(args.text_encoder),
            out=str(args.out), faces_dir=str(args.faces or ""), seed=args.seed,
            limit_dialogues=args.limit_dialogues, threads=args.threads, log_every=args.log_every,
            resume=args.resume, stop_after_epochs=args.stop_after_epochs, command=_command_line(),
            **overrides)
        result = train(opts)
    except UGotMeError as exc:  # TrainError, MeldError, CheckpointError: say what is wrong
        log.error("%s", exc)
        return 2
    for h in result.history:
        log.info("epoch %d: loss %.4f dev w-F1 %.2f (%.0f s)", h.epoch, h.train_loss, h.dev_weighted_f1,
                 h.seconds)
    if result.average is not None:
        log.info("mean of epochs %s: dev w-F1 %.2f (%s)", result.average.epochs,
                 result.average.dev_weighted_f1, "kept" if result.average.kept else "not kept")
    log.info("best dev w-F1 %.2f (%s) -> %s", result.best_dev_weighted_f1, result.best_model,
             result.checkpoint)
    return 0


# --- extract-faces -----------------------------------------------------------------------------

def _register_extract(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "extract-faces", help="store each MELD clip's active-speaker face sequence for training",
        description="For MELD-style clips (dia{D}_utt{U}.mp4), run the bundle's MTCNN detector, the "
                    "active-speaker rule and the face crop, and write one <clip>.npz per clip "
                    "(uint8 RGB crops, no pickle). Torch-free.")
    p.add_argument("--videos", required=True, type=cli_args.existing_dir, help="folder of dia{D}_utt{U}.mp4 clips")
    p.add_argument("--out", required=True, type=Path, help="folder for the .npz face sequences")
    p.add_argument("--bundle", required=True, type=cli_args.existing_dir, help="an exported bundle (its MTCNN graphs)")
    p.add_argument("--max-frames", type=cli_args.positive_int, default=None, help="default: the manifest's (100)")
    p.add_argument("--stride", type=cli_args.positive_int, default=1, help="use every n-th video frame")
    p.add_argument("--detect-max-side", type=cli_args.non_negative_int, default=640,
                   help="detect on a copy shrunk to this longer side (0: full size); crops come from "
                        "the full frame. Faster; misses faces smaller than ~40 px in 720p.")
    p.add_argument("--threads", type=cli_args.positive_int, default=1)
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(func=_run_extract)


def _run_extract(args: argparse.Namespace) -> int:
    from ugotme.runtime.errors import UGotMeError

    from ugotme.export.training.faces_extract import ExtractOptions, extract_folder

    try:
        summary = extract_folder(ExtractOptions(
            videos_dir=args.videos, out_dir=args.out, bundle_dir=args.bundle, max_frames=args.max_frames,
            stride=args.stride, detect_max_side=args.detect_max_side or None, threads=args.threads,
            overwrite=args.overwrite))
    except UGotMeError as exc:
        log.error("%s", exc)
        return 2
    log.info("%d clips: %d with faces, %d without, %d skipped", summary.clips, summary.with_faces,
             summary.without_faces, summary.skipped)
    return 0


# --- eval --------------------------------------------------------------------------------------

def _register_eval(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "eval", help="weighted-F1 of a bundle on MELD, through the runtime engine",
        description="Run an exported bundle through the torch-free runtime Engine over every MELD "
                    "dialogue in order (each utterance with its previous turns as context; reset "
                    "between dialogues) and print per-class F1 and weighted-F1 in the paper's layout.")
    p.add_argument("--bundle", required=True, type=cli_args.existing_dir, help="an exported bundle folder")
    p.add_argument("--meld", required=True, type=cli_args.existing_dir,
                   help="folder with the MELD {train,dev,test}_sent_emo.csv transcripts")
    p.add_argument("--split", choices=["dev", "test", "train"], default="test", help="which MELD split to score")
    p.add_argument("--videos", type=cli_args.existing_dir, default=None,
                   help="MELD clips dia{D}_utt{U}.mp4: their frames go through the engine's detector, "
                        "speaker rule and face encoder as deployed (without: text only)")
    p.add_argument("--predictions", type=cli_args.writable_file, default=None,
                   help="write per-utterance predictions CSV")
    p.add_argument("--prompt", choices=["training", "deployment"], default="training",
                   help="training: speaker names as the paper trains and evaluates; deployment: the "
                        "runtime's default prompt (no speaker names)")
    p.add_argument("--precision", choices=["fp32", "int8", "auto"], default="fp32",
                   help="which graph files of the bundle to run (int8 where the bundle kept them)")
    p.add_argument("--limit-dialogues", type=cli_args.non_negative_int, default=0,
                   help="score only the first N dialogues (0: all)")
    p.add_argument("--threads", type=cli_args.positive_int, default=1, help="onnxruntime intra-op threads per graph")
    p.add_argument("--json", type=cli_args.writable_file, default=None, help="write the figures as JSON")
    cli_args.add_ray_options(p, "the dialogues", "the figures equal the in-process run's. Starting Ray and "
                             "one engine per actor costs seconds")
    p.set_defaults(func=_run_eval)


def _run_eval(args: argparse.Namespace) -> int:
    from ugotme.runtime.errors import UGotMeError

    from ugotme.export.training.evaluate import EvalOptions, evaluate_bundle
    from ugotme.metrics import format_table

    try:
        if args.ray is not None:
            from ugotme.cluster import require_ray

            require_ray()
        result = evaluate_bundle(EvalOptions(
            bundle_dir=args.bundle, meld_dir=args.meld, split=args.split, videos_dir=args.videos,
            predictions=args.predictions, prompt=args.prompt, precision=args.precision,
            limit_dialogues=args.limit_dialogues, threads=args.threads, json_path=args.json,
            ray=args.ray, actors=args.actors))
    except UGotMeError as exc:
        log.error("%s", exc)
        return 2
    turn_graphs = ", ".join(f"{r} {result.precisions.get(r, '?')}" for r in ("text_encoder", "fusion"))
    sys.stdout.write(format_table(result.report, f"MELD {args.split} ({turn_graphs}; {args.prompt} prompt; "
                                                 f"{result.faces_used} utterances with faces)") + "\n")
    return 0


# --- pack-default ------------------------------------------------------------------------------

def _register_pack(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "pack-default", help="turn a training checkpoint into the shipped default weights",
        description="Write export/default_weights/vl2e_default.pt (only the tensors training changed, "
                    "float16; the base MiniLM comes from its package at export time) and "
                    "vl2e_default.json (config, seed, command, per-epoch figures) from a checkpoint "
                    "written by `ugotme train` with a partly frozen text encoder.")
    p.add_argument("--checkpoint", required=True, type=cli_args.existing_file)
    p.add_argument("--out", type=Path, default=None, help="default: export/default_weights/vl2e_default.pt")
    p.set_defaults(func=_run_pack)


def _run_pack(args: argparse.Namespace) -> int:
    from ugotme.runtime.errors import UGotMeError

    from ugotme.export.default_weights import DEFAULT_FILE, write_record, pack_default_weights

    out = args.out or DEFAULT_FILE
    try:
        summary = pack_default_weights(args.checkpoint, out)
        record = write_record(out, summary)
    except UGotMeError as exc:
        log.error("%s", exc)
        return 2
    log.info("default weights: %s (%.1f MB), record %s", out, summary["bytes"] / 1e6, record)
    return 0


# --- calibrate ---------------------------------------------------------------------------------

def _register_calibrate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate", help="fit per-class logit offsets of a trained checkpoint on MELD dev",
        description="Run a checkpoint written by `ugotme train` over MELD dev (its training prompt, "
                    "tokenizer and context), fit one offset per class on the logits for weighted-F1 "
                    "(coordinate ascent, export/training/calibrate.py), report a two-fold cross-validation "
                    "over dev dialogues, add the offsets to the classifier bias and save the result "
                    "(our checkpoint format, the fit recorded) to --out.")
    p.add_argument("--checkpoint", required=True, type=cli_args.existing_file)
    p.add_argument("--meld", required=True, type=cli_args.existing_dir, help="folder with dev_sent_emo.csv")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--threads", type=cli_args.positive_int, default=2)
    p.set_defaults(func=_run_calibrate)


def _run_calibrate(args: argparse.Namespace) -> int:
    from ugotme.runtime.errors import UGotMeError

    from ugotme.export.training.calibrate import calibrate_checkpoint

    if args.out.resolve() == args.checkpoint.resolve():
        log.error("--out must differ from --checkpoint (the uncalibrated checkpoint is kept)")
        return 2
    try:
        fit = calibrate_checkpoint(args.checkpoint, args.meld, args.out, threads=args.threads)
    except (UGotMeError, OSError) as exc:
        log.error("%s", exc)
        return 2
    sys.stdout.write(f"dev weighted-F1 {fit.weighted_f1_before:.2f} -> {fit.weighted_f1_after:.2f} with offsets "
                     f"{[round(b, 2) for b in fit.bias]}\n")
    for f in fit.folds:
        sys.stdout.write(f"  fold {f['fold']}: held-out {f['held_out']} utterances, weighted-F1 "
                         f"{f['held_out_wf1_before']:.2f} -> {f['held_out_wf1_after']:.2f}\n")
    return 0
