"""``ugotme bench``: per-stage and end-to-end latency of one or more bundles on this machine, side
by side with the same weights in PyTorch eager mode (the paper's way), in one run.

    ugotme bench --bundle DIR [--bundle DIR2 ...] [--quick] [--json FILE] [--plot FILE.png]
                 [--soak MINUTES] [--baseline/--no-baseline] [--partial-match RATE]

Prints a Markdown table, writes the JSON report (machine, versions, thread settings, every row's
median/p95/p99/min/max/runs and samples, targets) and a PNG of the latency distributions. Targets
are reported, never asserted: a missed target is information, not an error.
"""

from __future__ import annotations

import argparse
import gc
import logging
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from ugotme import cli_args
from ugotme.bench.server_process import engine_option as _engine_option
from typing import Any, Optional, Sequence

log = logging.getLogger(__name__)

__all__ = ["BenchOptions", "register", "run_bench", "PARTS"]

PARTS: tuple[str, ...] = ("stages", "baseline", "stream")


@dataclass(frozen=True)
class BenchOptions:
    """What ``ugotme bench`` measures. ``quick``: a few runs and a short stream (smoke test; the
    figures are indicative only)."""

    bundles: tuple[Path, ...]
    quick: bool = False
    json_path: Optional[Path] = None
    plot_path: Optional[Path] = None
    soak_minutes: float = 0.0
    baseline: bool = True
    threads: int = 2
    parts: tuple[str, ...] = PARTS
    turns: Optional[int] = None
    turn_seconds: float = 4.0
    precision: str = "auto"
    meld_dir: Optional[Path] = None
    server_log: Optional[Path] = None
    baseline_turns: Optional[int] = None
    exact_view: bool = False
    use_faces: str = "always"
    partial_match: Optional[float] = None
    partial_lead_s: float = 0.6
    quiet_turns: Optional[int] = None
    record: Optional[str] = None  # also stream with the server recording (frames mode): a paired run
    engine_options: tuple[tuple[str, Any], ...] = ()  # (flat name, value) for the stream server's EngineOptions
    extra_meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.bundles:
            raise ValueError("give at least one --bundle")
        unknown = [p for p in self.parts if p not in PARTS]
        if unknown:
            raise ValueError(f"unknown parts {unknown}; known: {PARTS}")
        if self.threads < 1 or self.soak_minutes < 0 or self.turn_seconds <= 0:
            raise ValueError("threads must be >= 1, soak >= 0, turn seconds > 0")
        if self.partial_match is not None and not 0.0 <= self.partial_match <= 1.0:
            raise ValueError(f"partial match rate must be in [0, 1], got {self.partial_match}")
        if self.partial_match is not None and not 0.0 <= self.partial_lead_s < self.turn_seconds:
            raise ValueError(f"partial lead must be in [0, turn seconds), got {self.partial_lead_s}")
        if self.quiet_turns is not None and self.quiet_turns < 0:
            raise ValueError(f"quiet turns must be >= 0, got {self.quiet_turns}")


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    p = sub.add_parser("bench", help="latency benchmarks of bundles vs the PyTorch baseline",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bundle", type=cli_args.existing_dir, action="append", required=True, metavar="DIR",
                   help="bundle folder (repeat to compare bundles in one run)")
    p.add_argument("--quick", action="store_true",
                   help="few runs, short stream, few baseline frames: checks that everything runs")
    p.add_argument("--json", type=cli_args.writable_file, metavar="FILE", help="write the JSON report here")
    p.add_argument("--plot", type=cli_args.writable_file, metavar="FILE.png", help="write the latency box plots here")
    p.add_argument("--soak", type=cli_args.non_negative_float, default=0.0, metavar="MINUTES",
                   help="after the timed turns keep streaming with a turn every --turn-seconds for this "
                        "long and report the server's RSS growth (default 0: off)")
    p.add_argument("--baseline", action=argparse.BooleanOptionalAction, default=True,
                   help="also run the same weights in PyTorch eager (needs the export extra; default on)")
    p.add_argument("--threads", type=cli_args.positive_int, default=2,
                   help="intra-op threads of the per-stage sessions and of torch (default 2); the "
                        "end-to-end server uses the engine's defaults (turn 2, vision 1)")
    p.add_argument("--parts", default=",".join(PARTS),
                   help=f"comma-separated subset of {','.join(PARTS)} (default all)")
    p.add_argument("--turns", type=cli_args.positive_int, default=None,
                   help="timed turns per bundle (default 20, quick 3)")
    p.add_argument("--turn-seconds", type=cli_args.positive_float, default=4.0,
                   help="seconds between turns = each turn's frame window (4 s = 100 frames at 25 FPS)")
    p.add_argument("--precision", default="auto", choices=["auto", "fp32", "int8"],
                   help="precision of the end-to-end server (auto: int8 where the bundle kept it)")
    p.add_argument("--baseline-turns", type=cli_args.positive_int, default=None,
                   help="timed baseline turns per bundle (default 2, quick 1): each computes up to 100 "
                        "frames in torch eager and takes tens of seconds on 2 cores")
    p.add_argument("--exact-view", action="store_true",
                   help="for each dynamic-padding bundle also run the end-to-end stream on an exact-padding "
                        "view of it (256 tokens, 100 face slots: the reference-exact mode's cost, same graphs)")
    p.add_argument("--use-faces", default="always", choices=["auto", "always", "never"],
                   help="the server's --use-faces (default always: the whole face path runs and "
                        "feeds the fusion even with an untrained face encoder, so the latency is the full "
                        "path's; auto answers untrained bundles from text alone)")
    p.add_argument("--partial-match", type=cli_args.fraction, default=None, metavar="RATE",
                   help="after the cold turns, as many turns again preceded by interim transcripts "
                        "(turn_partial) whose last one equals the final text with this probability (e.g. 0.8; "
                        "otherwise it lacks the last word): rows for matched and differing turns. Default: off")
    p.add_argument("--partial-lead", type=cli_args.non_negative_float, default=0.6, metavar="SECONDS",
                   help="with --partial-match: the last partial comes this long before the turn (a streaming "
                        "ASR's endpointing silence; default 0.6 s; the two before it 0.4 s and 1 s earlier)")
    p.add_argument("--quiet-turns", type=cli_args.non_negative_int, default=None,
                   help="timed turns before any frame is streamed (the turn path with the vision worker idle; "
                        "default 3, quick 2; 0: skip)")
    p.add_argument("--record", choices=["all", "turns", "none"], default=None,
                   help="also run the end-to-end stream with the server recording its sessions "
                        "(serve --record, --record-frames as given) into a temporary folder: rows "
                        "labelled '(record MODE)' beside the unrecorded ones")
    p.add_argument("--engine-option", action="append", default=[], type=_engine_option, metavar="NAME=VALUE",
                   help="an EngineOptions field of the end-to-end server by its flat name, e.g. "
                        "speculate_hold=never (repeatable; VALUE read as JSON, else a string)")
    p.add_argument("--meld-dir", type=cli_args.existing_dir, default=None,
                   help="MELD csv folder for real dialogue text (default $UGOTME_MELD_DIR, else "
                        "../shared/data/meld from the working directory or the checkout)")
    p.add_argument("--server-log", type=cli_args.writable_file, default=None,
                   help="append the server process's log here")
    p.set_defaults(func=_run_cli)


def _run_cli(args: argparse.Namespace) -> int:
    parts = tuple(s.strip() for s in args.parts.split(",") if s.strip())
    if not args.baseline:
        parts = tuple(p for p in parts if p != "baseline")
    try:
        opts = BenchOptions(bundles=tuple(args.bundle), quick=args.quick, json_path=args.json,
                            plot_path=args.plot, soak_minutes=args.soak, baseline=args.baseline,
                            threads=args.threads, parts=parts, turns=args.turns,
                            turn_seconds=args.turn_seconds, precision=args.precision,
                            meld_dir=args.meld_dir, server_log=args.server_log,
                            baseline_turns=args.baseline_turns, exact_view=args.exact_view,
                            use_faces=args.use_faces, partial_match=args.partial_match,
                            quiet_turns=args.quiet_turns, partial_lead_s=args.partial_lead,
                            record=args.record, engine_options=tuple(args.engine_option),
                            extra_meta={"argv": list(sys.argv)})
    except ValueError as exc:
        log.error("%s", exc)
        return 2
    for b in opts.bundles:
        if not (Path(b) / "manifest.json").is_file():
            log.error("%s is not a bundle folder (no manifest.json)", b)
            return 2
    report = run_bench(opts)
    sys.stdout.write(report["table"] + "\n\n" + report["targets_text"] + "\n")
    return 0


def run_bench(opts: BenchOptions) -> dict[str, Any]:
    """Measure every bundle; returns {"rows", "meta", "table", "targets", "targets_text"} and writes
    the JSON/PNG files the options name."""

    from ugotme.runtime.engine import EngineOptions
    from ugotme.runtime.bundle.manifest import Manifest
    from .dialogue import load_dialogues
    from .machine import load_average, machine_info, versions
    from .report import format_table, write_json, write_plot
    from .stages import StageOptions
    from .stats import TimingPlan
    from .streaming import StreamOptions
    from .targets import evaluate, format_targets

    t0 = time.monotonic()
    text = load_dialogues(opts.meld_dir)
    plan = TimingPlan(warmup=1, runs=5, min_runs=3, max_seconds=1.5) if opts.quick else \
        TimingPlan(warmup=3, runs=20, min_runs=5, max_seconds=8.0)
    stage_opts = StageOptions(threads=opts.threads, plan=plan, frame_count=4 if opts.quick else 10)
    stream_opts = StreamOptions(
        turns=opts.turns if opts.turns is not None else (3 if opts.quick else 20),
        warmup_turns=1 if opts.quick else 2, idle_seconds=2.0 if opts.quick else 8.0,
        turn_seconds=opts.turn_seconds, soak_minutes=opts.soak_minutes, precision=opts.precision,
        use_faces=opts.use_faces, distinct_frames=10 if opts.quick else 50, partial_match=opts.partial_match,
        partial_lead_s=opts.partial_lead_s, engine_options=opts.engine_options,
        quiet_turns=opts.quiet_turns if opts.quiet_turns is not None else (2 if opts.quick else 3))
    # No warm-up turn: the torch stage rows ran the same models just before; each turn is ~30 s.
    baseline_runs = opts.baseline_turns or (1 if opts.quick else 2)
    baseline_plan = TimingPlan(warmup=0, runs=baseline_runs, min_runs=baseline_runs, max_seconds=0.0)
    baseline_frames = 5 if opts.quick else 100
    meta: dict[str, Any] = {
        "machine": machine_info(), "versions": versions(), "quick": opts.quick,
        "text_source": text.source, **opts.extra_meta,
        "threads": {"stage_sessions_intra_op": opts.threads, "stage_sessions_inter_op": 1,
                    "ort_allow_spinning": False, "torch_threads": opts.threads,
                    "server": "EngineOptions defaults: turn_threads 2, vision_threads 1, spinning off"},
        "server_engine_options": {k: (str(v) if isinstance(v, Path) else v)
                                  for k, v in EngineOptions.of(**dict(opts.engine_options)).to_flat().items()},
        "stream": {"fps": stream_opts.fps, "size": f"{stream_opts.width}x{stream_opts.height}",
                   "turn_seconds": stream_opts.turn_seconds, "turns": stream_opts.turns,
                   "precision": stream_opts.precision, "use_faces": stream_opts.use_faces,
                   "partial_match": stream_opts.partial_match, "partial_lead_s": stream_opts.partial_lead_s,
                   "quiet_turns": stream_opts.quiet_turns},
        "bundles": {}, "load_average_start": list(load_average())}
    rows = []
    for bundle in opts.bundles:
        manifest = Manifest.load(Path(bundle))
        label = bundle_label(manifest)
        meta["bundles"][label] = {"path": str(Path(bundle).resolve()), "name": manifest.bundle_name,
                                  "version": manifest.bundle_version, "variant": manifest.fusion.variant,
                                  "padding": manifest.fusion.padding,
                                  "untrained": manifest.untrained_components,
                                  "files_mb": {r: {p: round(f.size_bytes / 1e6, 1) for p, f in g.files.items()}
                                               for r, g in manifest.graphs.items()}}
        rows.extend(_bench_bundle(Path(bundle), label, opts, text, stage_opts, stream_opts, baseline_plan,
                                  baseline_frames, meta["bundles"][label]))
        if opts.exact_view and manifest.fusion.padding == "dynamic" and "stream" in opts.parts:
            rows.extend(_bench_exact_view(Path(bundle), opts, text, stream_opts, meta))
    meta["load_average_end"] = list(load_average())
    meta["elapsed_s"] = time.monotonic() - t0
    targets = evaluate(rows, meta)
    meta["targets"] = targets
    table = format_table(rows, meta["machine"])
    if opts.json_path:
        write_json(opts.json_path, rows, meta)
    if opts.plot_path:
        write_plot(opts.plot_path, rows)
    return {"rows": rows, "meta": meta, "table": table, "targets": targets,
            "targets_text": format_targets(targets)}


def bundle_label(manifest: Any) -> str:
    """A short name for a bundle in the table: ``default masked/dynamic``."""
    name = manifest.bundle_name.removeprefix("ugotme-")
    return f"{name} {manifest.fusion.variant}/{manifest.fusion.padding}"


def _bench_bundle(bundle: Path, label: str, opts: BenchOptions, text: Any, stage_opts: Any,
                  stream_opts: Any, baseline_plan: Any, baseline_frames: int,
                  bundle_meta: dict[str, Any]) -> list:
    from .baseline import BaselineUnavailable, TorchBaseline, pin_torch_threads
    from .frames import jpeg_frames
    from .report import set_ratio
    from .stages import OrtStages, StageInputs
    from .streaming import run_stream

    rows: list = []
    log.info("bench %s (%s)", label, bundle)
    ours = OrtStages(bundle, label, stage_opts)
    inputs = StageInputs.build(text, stage_opts.frame_count)
    inputs.faces = ours.face_batch(inputs, max(stage_opts.face_batches))
    if "stages" in opts.parts:
        for row in ours.rows(inputs):
            log.info("  %s: median %.3f ms", row.name, row.median)
            rows.append(row)
    if "baseline" in opts.parts:
        try:
            bundle_meta["torch_threads"] = pin_torch_threads(opts.threads)
            base = TorchBaseline.from_bundle(bundle, label, opts.meld_dir)
        except BaselineUnavailable as exc:
            log.warning("no PyTorch baseline for %s: %s", label, exc)
            bundle_meta["baseline"] = f"unavailable: {exc}"
        else:
            bundle_meta["baseline_parity"] = base.parity(ours, inputs)
            log.info("  baseline parity: %s", bundle_meta["baseline_parity"])
            if "stages" in opts.parts:
                for row in base.stage_rows(inputs, stage_opts.plan, stage_opts.text_lengths,
                                           stage_opts.face_batches, ours.tokenizer):
                    log.info("  %s: median %.3f ms", row.name, row.median)
                    rows.append(row)
            jpegs = jpeg_frames(stream_opts.width, stream_opts.height, stream_opts.distinct_frames)
            turn_jpegs = [jpegs[i % len(jpegs)] for i in range(baseline_frames)]
            size = f"{stream_opts.width}x{stream_opts.height}"
            for row in base.turn_rows(turn_jpegs, size, text, ours, baseline_plan):
                log.info("  %s: median %.1f ms", row.name, row.median)
                rows.append(row)
            del base
            gc.collect()
    ours.release()
    if "stream" in opts.parts:
        stream_rows, raw = run_stream(bundle, label, text, stream_opts, opts.server_log)
        bundle_meta["stream"] = {k: v for k, v in raw.items() if k != "turns"}
        rows.extend(stream_rows)
        if opts.record is not None:
            rows.extend(_recorded_stream(bundle, label, opts, text, stream_opts, bundle_meta))
    _link_ratios(rows, set_ratio)
    return rows


def _recorded_stream(bundle: Path, label: str, opts: BenchOptions, text: Any, stream_opts: Any,
                     bundle_meta: dict[str, Any]) -> list:
    """The same stream with the server recording (``opts.record`` frames): the recording's cost."""
    import dataclasses

    from .report import value_row
    from .streaming import run_stream

    rec_label = f"{label} (record {opts.record})"
    rows, raw = run_stream(bundle, rec_label, text, dataclasses.replace(stream_opts, record_frames=opts.record),
                           opts.server_log)
    bundle_meta["stream_recorded"] = {k: v for k, v in raw.items() if k != "turns"}
    recording = (raw.get("server_stats_end") or {}).get("recording") or {}
    wall = raw["streaming_with_turns"]["wall_s"]
    rows.append(value_row("recording: bytes written (whole run)", "stream", recording.get("bytes_written", 0) / 2**20,
                          "MB", rec_label, f"frames kept {recording.get('frames_written', 0)}, turns "
                          f"{recording.get('turns_written', 0)}, queue drops {recording.get('queue_dropped', 0)}, "
                          f"write errors {recording.get('write_errors', 0)}; timed phase {wall:.0f} s",
                          **{k: v for k, v in recording.items() if isinstance(v, (int, float))}))
    return rows


def _bench_exact_view(bundle: Path, opts: BenchOptions, text: Any, stream_opts: Any,
                      meta: dict[str, Any]) -> list:
    import tempfile

    from ugotme.runtime.bundle.manifest import Manifest
    from .padding_view import exact_padding_view
    from .streaming import run_stream

    with tempfile.TemporaryDirectory(prefix="ugotme-exact-view-") as tmp:
        view = exact_padding_view(bundle, Path(tmp) / "view")
        manifest = Manifest.load(view)
        label = bundle_label(manifest) + " (view)"
        info = {"path": str(Path(bundle).resolve()), "name": manifest.bundle_name,
                "version": manifest.bundle_version, "variant": manifest.fusion.variant, "padding": "exact",
                "untrained": manifest.untrained_components,
                "view": "exact-padding view of the bundle above (same graphs; text padded to "
                        f"{manifest.fusion.text_tokens} tokens, {manifest.fusion.max_frames} face slots)",
                "pad_states": manifest.text.pad_states}
        meta["bundles"][label] = info
        rows, raw = run_stream(view, label, text, stream_opts, opts.server_log)
        info["stream"] = {k: v for k, v in raw.items() if k != "turns"}
    return rows


def _link_ratios(rows: Sequence[Any], set_ratio: Any) -> None:
    """Ours vs torch-eager ratios for the pairs measured in this run."""
    by_name = {r.name: r for r in rows}
    for r in rows:
        n = r.name
        ref = None
        if n.startswith("mtcnn ") and " ours" in n:
            ref = by_name.get(f"mtcnn {n.split()[1]} torch-eager")
        elif n.startswith("face_encoder ") and " torch " not in n:
            ref = by_name.get(f"face_encoder {n.split()[1]} torch per face")
        elif n.startswith("text_encoder ") and not n.endswith(" torch"):
            ref = by_name.get(f"text_encoder {n.split()[1]} tok torch")
        elif n.startswith("turn end -> command"):
            ref = by_name.get("turn baseline (end of turn, torch eager)")
        if ref is not None:
            set_ratio(r, ref)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``python -m ugotme.bench.cli ...`` (same as ``ugotme bench ...``)."""
    parser = argparse.ArgumentParser(prog="ugotme")
    sub = parser.add_subparsers(dest="command")
    register(sub)
    args = parser.parse_args(["bench", *(argv if argv is not None else sys.argv[1:])])
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
