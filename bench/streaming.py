"""End to end through the real server: 1280x720 JPEG frames stream at 25 FPS over loopback while
turns come every few seconds; the turn round trip is timed at the client.

The server runs as its own process (``server_process.py``) so that its CPU time, per-thread CPU
(the vision worker, the frame receiver) and memory (``/proc/PID``: VmRSS now, VmHWM peak) are its
own. The client is the robot side of the native protocol (``robot_client.link.NativeLink``): a
streaming thread sends pre-encoded scene frames on the PUSH socket; the main thread sends turns
(real dialogue text, each turn's window = the last ``turn_seconds`` of frames) on the DEALER
socket and waits for each reply.

Phases: ``quiet_turns`` turns before any frame is streamed (the turn path with the vision worker
idle; the first timed cold turns repeat their prompts, so the stream's cost is read like against
like), ``idle_seconds`` of streaming alone (can the vision worker keep up with 25 FPS, and at what
CPU share?), ``warmup_turns`` untimed turns, ``turns`` timed cold turns (no partial transcripts),
then with ``partial_match`` set as many turns again preceded by timed ``turn_partial`` messages
(three, ``partial_lead_s`` + 1.0 / + 0.4 / + 0 s before the turn end: a streaming ASR's final
follows its last interim hypothesis by the endpointing silence; the last one equals the final text
with that probability, else it lacks the last word), then
optionally a soak (``soak_minutes``) with RSS sampled every ``rss_every_s``. CPU is reported per
named server thread (the names and native ids the server process reports at start; task times
via psutil) and for the rest (onnxruntime's pool threads).
"""

from __future__ import annotations

import json
import logging
import os
import random
import selectors
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from .dialogue import DialogueText
from .frames import jpeg_frames
from .machine import largest_mappings, peak_rss_mb, rss_mb
from .report import Row, latency_row, value_row

log = logging.getLogger(__name__)

__all__ = ["StreamOptions", "ServerProcess", "run_stream", "StreamError"]

TIMING_KEYS = ("vision_wait_ms", "vision_tail_ms", "tokenize_ms", "text_encoder_ms", "fusion_ms",
               "policy_ms", "total_ms", "queue_ms", "server_ms")


class StreamError(RuntimeError):
    """The server process failed to start or died during the run."""


@dataclass(frozen=True)
class StreamOptions:
    fps: float = 25.0
    width: int = 1280
    height: int = 720
    distinct_frames: int = 50  # one sway cycle of the scene (2 s at 25 FPS), cycled
    turn_seconds: float = 4.0  # utterance window: 100 frames at 25 FPS
    idle_seconds: float = 8.0
    warmup_turns: int = 2
    turns: int = 20
    soak_minutes: float = 0.0
    rss_every_s: float = 5.0
    precision: str = "auto"
    use_faces: str = "always"  # EngineOptions.use_faces of the server: the face path runs even untrained
    start_timeout_s: float = 600.0
    turn_timeout_s: float = 60.0
    record_frames: Optional[str] = None  # the server records its sessions (serve --record-frames); None: off
    quiet_turns: int = 3  # timed turns before streaming starts (worker idle); 0: skip
    partial_match: Optional[float] = None  # with partials: probability that the last one is the final text
    partial_lead_s: float = 0.6  # the last partial comes this long before the turn (ASR endpointing)
    engine_options: tuple[tuple[str, Any], ...] = ()  # (flat name, value) for the server's EngineOptions
    seed: int = 0


class ServerProcess:
    """``python -m ugotme.bench.server_process`` as a child process (see the module docstring)."""

    def __init__(self, bundle: Path, precision: str, log_file: Optional[Path] = None,
                 start_timeout_s: float = 600.0, use_faces: str = "always",
                 record: Optional[tuple[Path, str]] = None,
                 engine_options: tuple[tuple[str, Any], ...] = ()) -> None:
        cmd = [sys.executable, "-m", "ugotme.bench.server_process", str(bundle), "--precision", precision,
               "--use-faces", use_faces] + [f"--engine-option={n}={json.dumps(v)}" for n, v in engine_options]
        if record is not None:  # (folder, frames mode)
            cmd += ["--record", str(record[0]), "--record-frames", record[1]]
        self._own_log = log_file is None
        if log_file is None:
            fd, name = tempfile.mkstemp(prefix="ugotme-bench-server-", suffix=".log")
            os.close(fd)
            log_file = Path(name)
        self.log_file = Path(log_file)
        self._log = open(self.log_file, "ab")
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log)
        try:
            self.info = self._ready(start_timeout_s)
        except BaseException:
            self.close(keep_log=True)
            raise
        self.pid: int = int(self.info["pid"])
        self.threads: dict[str, int] = dict(self.info.get("threads", {}))

    def log_tail(self, lines: int = 20) -> str:
        try:
            return "\n".join(self.log_file.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""

    def _ready(self, timeout: float) -> dict[str, Any]:
        sel = selectors.DefaultSelector()
        assert self.proc.stdout is not None  # Popen(stdout=PIPE) always sets it
        sel.register(self.proc.stdout, selectors.EVENT_READ)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                self._log.flush()
                raise StreamError(f"server process exited with {self.proc.returncode} before it was ready; "
                                  f"its log ({self.log_file}):\n{self.log_tail()}")
            if sel.select(timeout=0.5):
                line = self.proc.stdout.readline()
                if not line:
                    continue
                return json.loads(line)
        raise StreamError(f"server process not ready within {timeout:.0f} s")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def close(self, keep_log: bool = False) -> None:
        if self.proc.stdin is not None and not self.proc.stdin.closed:
            try:
                self.proc.stdin.close()
            except OSError:
                pass
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            log.warning("server process %d did not stop; killing it", self.proc.pid)
            self.proc.kill()
            self.proc.wait(timeout=10)
        self._log.close()
        if self._own_log and not keep_log and self.proc.returncode == 0:
            self.log_file.unlink(missing_ok=True)

    def __enter__(self) -> "ServerProcess":
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        self.close(keep_log=exc_type is not None)


@dataclass
class _Streamer:
    """Sends frames at ``fps`` on its own thread; never blocks (a refused frame is counted)."""

    link: Any
    frames: list[bytes]
    fps: float
    width: int
    height: int
    sent: int = 0
    refused: int = 0
    late: int = 0
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: Optional[threading.Thread] = None

    def start(self) -> "_Streamer":
        self._thread = threading.Thread(target=self._loop, name="bench-camera", daemon=True)
        self._thread.start()
        return self

    def _loop(self) -> None:
        period = 1.0 / self.fps
        next_t = time.monotonic()
        i = 0
        while not self._stop.is_set():
            ok = self.link.send_frame(self.frames[i % len(self.frames)], time.time(), "jpeg",
                                      self.width, self.height)
            self.sent += int(ok)
            self.refused += int(not ok)
            i += 1
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            elif delay < -period:
                self.late += 1
                next_t = time.monotonic()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)


@dataclass
class _CpuSnap:
    wall: float
    process: float
    threads: dict[int, float]
    engine: dict[str, Any]


def _cpu_snap(proc: Any, link: Any) -> _CpuSnap:
    times = proc.cpu_times()
    threads = {t.id: t.user_time + t.system_time for t in proc.threads()}
    return _CpuSnap(time.monotonic(), times.user + times.system, threads, dict(link.stats().engine))


def _shares(a: _CpuSnap, b: _CpuSnap, tids: dict[str, int]) -> dict[str, float]:
    wall = max(b.wall - a.wall, 1e-9)
    out = {"server_process_cores": (b.process - a.process) / wall, "wall_s": wall}
    named = 0.0
    for name, tid in sorted(tids.items()):
        if tid in b.threads:
            cores = (b.threads[tid] - a.threads.get(tid, 0.0)) / wall
            out[f"thread {name} cores"] = cores
            named += cores
    out["other threads cores"] = out["server_process_cores"] - named  # onnxruntime pools, zmq I/O
    for key in ("frames_received", "frames_decoded", "frames_strided", "frames_strided_turn_end",
                "frames_dropped", "frames_tail",
                "decode_errors", "faces_found", "faces_reused", "faces_encoded_tail", "frames_parked",
                "partials_received", "partials_encoded", "partials_hit", "partials_missed",
                "partials_superseded", "partials_cancelled"):
        if key in b.engine:
            out[key] = float(b.engine.get(key, 0) - a.engine.get(key, 0))
    out["decoded_fps"] = out.get("frames_decoded", 0.0) / wall
    out["received_fps"] = out.get("frames_received", 0.0) / wall
    return out


def run_stream(bundle: Path, label: str, text: DialogueText, options: StreamOptions,
               log_file: Optional[Path] = None) -> tuple[list[Row], dict[str, Any]]:
    """Start the server on ``bundle``, stream, send turns; returns rows and the raw figures."""
    import psutil

    from ugotme.robot_client.link import LinkOptions, NativeLink

    frames = jpeg_frames(options.width, options.height, options.distinct_frames)
    size = f"{options.width}x{options.height}"
    raw: dict[str, Any] = {"bundle": str(bundle), "precision": options.precision,
                           "use_faces": options.use_faces, "frame_size": size,
                           "fps": options.fps, "turn_seconds": options.turn_seconds,
                           "jpeg_bytes_mean": sum(map(len, frames)) / len(frames),
                           "record_frames": options.record_frames}
    rows: list[Row] = []
    t_start = time.monotonic()
    record_dir = tempfile.TemporaryDirectory(prefix="ugotme-bench-record-")  # a recording server writes here
    record = (Path(record_dir.name), options.record_frames) if options.record_frames else None
    with record_dir, ServerProcess(bundle, options.precision, log_file, options.start_timeout_s, options.use_faces,
                                   record, options.engine_options) as server:
        raw["server_start_s"] = time.monotonic() - t_start
        raw["rss_after_start_mb"] = rss_mb(server.pid)
        proc = psutil.Process(server.pid)
        tids = {k: v for k, v in server.threads.items() if k.startswith("ugotme-")}
        link = NativeLink(LinkOptions(frame_port=int(server.info["frame_port"]),
                                      turn_port=int(server.info["turn_port"]),
                                      timeout_s=options.turn_timeout_s))
        streamer = _Streamer(link, frames, options.fps, options.width, options.height)
        try:
            info = link.describe(timeout_s=30)
            raw["server_bundle_version"] = info.bundle_version
            turns = _TurnDriver(link, text, options)
            if options.quiet_turns > 0:  # the turn path alone: no frames yet, the worker idle
                turns.run(options.warmup_turns, record=False)
                turns.run(options.quiet_turns, record=True, server=server, kind="quiet")
                turns.restart()  # the first timed cold turns repeat these prompts, in the stream
            streamer.start()
            time.sleep(min(2.0, options.idle_seconds))  # let the worker reach steady state
            a = _cpu_snap(proc, link)
            time.sleep(options.idle_seconds)
            b = _cpu_snap(proc, link)
            raw["idle_streaming"] = _shares(a, b, tids)

            turns.run(options.warmup_turns, record=False)
            a = _cpu_snap(proc, link)
            turns.run(options.turns, record=True, server=server)
            b = _cpu_snap(proc, link)
            raw["streaming_with_turns"] = _shares(a, b, tids)
            if options.partial_match is not None:
                turns.run(1, record=False, partials=True)  # makes the speculation sessions
                a = _cpu_snap(proc, link)
                turns.run(options.turns, record=True, server=server, partials=True)
                b = _cpu_snap(proc, link)
                raw["streaming_with_partial_turns"] = _shares(a, b, tids)
            raw["rss_after_turns_mb"] = rss_mb(server.pid)
            if options.soak_minutes > 0:
                raw["soak"] = turns.soak(options.soak_minutes * 60.0, server, options.rss_every_s)
            raw["peak_rss_mb"] = peak_rss_mb(server.pid)
            raw["largest_mappings"] = largest_mappings(server.pid)
            raw["rss_end_mb"] = rss_mb(server.pid)
            raw["client"] = {"frames_sent": streamer.sent, "frames_refused": streamer.refused,
                             "schedule_slips": streamer.late}
            raw["turns"] = turns.records
            raw["server_stats_end"] = _plain(link.stats())
        finally:
            streamer.stop()
            link.close()
        if not server.alive():
            raise StreamError(f"the server process died during the run; its log:\n{server.log_tail()}")
    rows.extend(_rows(label, size, raw, options))
    return rows, raw


def _plain(msg: Any) -> dict[str, Any]:
    import dataclasses

    return {k: v for k, v in dataclasses.asdict(msg).items()}


class _TurnDriver:
    """Sends one turn every ``turn_seconds`` (window = the last ``turn_seconds`` of frames)."""

    def __init__(self, link: Any, text: DialogueText, options: StreamOptions) -> None:
        self.link = link
        self.options = options
        self.script = text.turns()
        self.pos = 0
        self.dialogue = -1
        self.records: list[dict[str, Any]] = []
        self.last_end = time.time()
        self._rng = random.Random(options.seed)
        lead = options.partial_lead_s
        self._offsets = (lead + 1.0, lead + 0.4, lead)

    def _partials(self, utt: str) -> tuple[str, list[str]]:
        """The turn's kind and its partial transcripts: growing prefixes whose last one is the
        final text ("matched", with probability partial_match) or lacks its last word ("differed")."""
        words = utt.split()
        n = len(self._offsets)
        prefixes = [" ".join(words[:max(1, round(len(words) * (i + 1) / n))]) for i in range(n)]
        if self._rng.random() < float(self.options.partial_match or 0.0):
            return "matched", prefixes[:-1] + [utt]
        last = " ".join(words[:-1]) if len(words) > 1 else utt + " uh"
        return "differed", prefixes[:-1] + [last]

    def restart(self) -> None:
        """Start the script again (a reset before the next turn), so the next turns repeat the prompts."""
        self.pos = 0
        self.dialogue = -1

    def _frames_done(self) -> float:
        engine = self.link.stats().engine
        return float(engine.get("frames_decoded", 0))

    def _one(self, record: bool, kind: str = "cold", partials: bool = False) -> float:
        d, utt = self.script[self.pos % len(self.script)]
        self.pos += 1
        if d != self.dialogue:
            self.link.reset()
            self.dialogue = d
        end_at = self.last_end + self.options.turn_seconds
        texts: list[str] = []
        if partials:
            kind, texts = self._partials(utt)
        for offset, partial in zip(self._offsets, texts):
            _sleep_until(end_at - offset)
            self.link.turn_partial(partial, time.time())
        _sleep_until(end_at)
        frames_before = self._frames_done() if record else 0.0
        end = time.time()
        t0 = time.perf_counter()
        reply = self.link.turn(utt, end=end, start=end - self.options.turn_seconds)
        rtt = (time.perf_counter() - t0) * 1e3
        self.last_end = end
        if record:
            frames = self._frames_done() - frames_before
            self.records.append({"rtt_ms": rtt, "timings": dict(reply.timings), "face_frames": reply.face_frames,
                                 "frames_in_window": reply.frames_in_window,
                                 "frames_skipped": reply.frames_skipped, "used_faces": reply.used_faces,
                                 "chars": len(utt), "kind": kind, "partials": len(texts),
                                 "speculative": "speculative_text" in (reply.note_codes or []),
                                 "frames_during_turn": frames})
        return rtt

    def run(self, n: int, record: bool, server: Optional[ServerProcess] = None, kind: str = "cold",
            partials: bool = False) -> None:
        for _ in range(n):
            self._one(record, kind, partials)
            if server is not None and not server.alive():
                raise StreamError("the server process died")

    def soak(self, seconds: float, server: ServerProcess, every_s: float) -> dict[str, Any]:
        t0 = time.monotonic()
        samples = [(0.0, rss_mb(server.pid))]
        rtts = []
        next_sample = t0 + every_s
        while time.monotonic() - t0 < seconds:
            rtts.append(self._one(record=False))
            if not server.alive():
                raise StreamError("the server process died during the soak")
            if time.monotonic() >= next_sample:
                samples.append((time.monotonic() - t0, rss_mb(server.pid)))
                next_sample += every_s
        samples.append((time.monotonic() - t0, rss_mb(server.pid)))
        return {"seconds": time.monotonic() - t0, "turns": len(rtts), "rss_samples_mb": samples,
                "rss_growth_mb": samples[-1][1] - samples[0][1], "rtt_ms": rtts}


def _sleep_until(t: float) -> None:
    delay = t - time.time()
    if delay > 0:
        time.sleep(delay)


_KIND_NAMES = {"cold": "", "matched": ", last partial matched", "differed": ", last partial differed"}


def _rows(label: str, size: str, raw: dict[str, Any], options: StreamOptions) -> list[Row]:
    rows: list[Row] = []
    every = raw["turns"]
    rows.extend(_turn_rows(label, size, [r for r in every if r["kind"] == "cold"], options, ""))
    for kind in ("matched", "differed"):
        recs = [r for r in every if r["kind"] == kind]
        if recs:
            hits = sum(r["speculative"] for r in recs)
            rows.extend(_turn_rows(label, size, recs, options, _KIND_NAMES[kind],
                                   f"; {hits} of {len(recs)} answered from a speculative encoding"))
    quiet = [r for r in every if r["kind"] == "quiet"]
    if quiet:
        rows.append(latency_row("turn path, no frames streaming (worker idle): turn end -> command", "e2e",
                                [r["rtt_ms"] for r in quiet], label, "before the stream starts: text-only turns"))
        for key in ("text_encoder_ms", "fusion_ms"):
            rows.append(latency_row(f"  worker idle, server part: {key[:-3]}", "e2e",
                                    [r["timings"][key] for r in quiet if key in r["timings"]], label,
                                    "from the reply's timings"))
        same = [r for r in every if r["kind"] == "cold"][:len(quiet)]
        if len(same) == len(quiet):  # like against like: the text encoder's time depends on the prompt's length
            rows.append(latency_row("  the same prompts in the stream, server part: text_encoder", "e2e",
                                    [r["timings"]["text_encoder_ms"] for r in same], label,
                                    f"the first {len(same)} timed cold turns (their prompts are the quiet turns')"))
    during = [r for r in every if r["kind"] != "quiet"]
    if during:
        secs = sum(r["rtt_ms"] for r in during) / 1e3
        rows.append(value_row("vision worker during turns: frames decoded per s", "stream",
                              sum(r["frames_during_turn"] for r in during) / max(secs, 1e-9), "FPS", label,
                              f"engine frames_decoded between each turn's send and its reply, {len(during)} turns "
                              f"({secs:.1f} s)"))
    for phase, name in (("idle_streaming", "streaming only"), ("streaming_with_turns", "streaming + turns"),
                        ("streaming_with_partial_turns", "streaming + turns with partials")):
        if phase not in raw:
            continue
        s = raw[phase]
        rows.append(value_row(f"{name}: frames decoded per s", "stream", s["decoded_fps"], "FPS", label,
                              f"received {s['received_fps']:.1f}/s; strided {s.get('frames_strided', 0):.0f} "
                              f"({s.get('frames_strided_turn_end', 0):.0f} of them at turn ends), "
                              f"dropped {s.get('frames_dropped', 0):.0f}, at turn end {s.get('frames_tail', 0):.0f} "
                              f"over {s['wall_s']:.0f} s", **s))
        threads = ", ".join(f"{k[len('thread '):-len(' cores')]} {v:.2f}" for k, v in s.items()
                            if k.startswith("thread "))
        rows.append(value_row(f"{name}: server CPU", "stream", s["server_process_cores"], "cores", label,
                              f"per thread (cores): {threads}, other threads {s.get('other threads cores', 0):.2f}"))
    big = raw.get("largest_mappings") or [{}]
    top = (f"; largest mapping {big[0].get('size_mb', 0):.0f} MB {big[0].get('path') or 'anonymous'} with "
           f"{big[0].get('rss_mb', 0):.0f} MB resident" if big[0] else "")
    rows.append(value_row("server peak RSS", "memory", raw["peak_rss_mb"], "MB", label,
                          f"VmHWM; RSS after start {raw['rss_after_start_mb']:.0f} MB, at end "
                          f"{raw['rss_end_mb']:.0f} MB{top}"))
    if "soak" in raw:
        soak = raw["soak"]
        rows.append(value_row(f"RSS growth over {soak['seconds'] / 60:.1f} min soak", "memory",
                              soak["rss_growth_mb"], "MB", label,
                              f"{soak['turns']} turns while streaming; RSS {soak['rss_samples_mb'][0][1]:.0f} -> "
                              f"{soak['rss_samples_mb'][-1][1]:.0f} MB"))
    return rows


def _turn_rows(label: str, size: str, recs: list[dict[str, Any]], options: StreamOptions, suffix: str,
               extra_note: str = "") -> list[Row]:
    """The round-trip row of one kind of turn and its server parts."""
    rows: list[Row] = []
    if not recs:
        return rows
    faces = [r["face_frames"] for r in recs]
    windows = [r["frames_in_window"] for r in recs]
    rows.append(latency_row(f"turn end -> command, streaming {size}@{options.fps:g}{suffix}", "e2e",
                            [r["rtt_ms"] for r in recs], label,
                            f"client round trip over loopback, precision {options.precision}; faces/turn "
                            f"{min(faces)}-{max(faces)} of {min(windows)}-{max(windows)} frames in window"
                            f"{extra_note}"))
    for key in TIMING_KEYS:
        vals = [r["timings"][key] for r in recs if key in r["timings"]]
        if vals and key != "total_ms":
            rows.append(latency_row(f"  server part{suffix}: {key[:-3]}", "e2e", vals, label,
                                    "from the reply's timings"))
    return rows
