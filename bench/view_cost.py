"""What the operator view costs the server: ``python -m ugotme.bench.view_cost --bundle DIR``.

Runs a real ``ugotme serve`` process three ways, in turn: without ``--view``; with ``--view`` and
nobody watching; with ``--view`` and one browser-like reader (a child process that reads the event
stream and throws it away: the browser's own CPU is not the server's). Each time it streams the
robot client's 1280x720 scene at 25 FPS over loopback and sends a human turn every few seconds,
then reports the server process's CPU (cores), frames decoded per second and the server-side turn
latency. Prints a Markdown table and, with ``--json F``, writes the figures. Measures; asserts
nothing.
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from ugotme.bench.frames import jpeg_frames
from ugotme.bench.machine import load_average, machine_info

CONDITIONS = ("no view", "view, nobody watching", "view, one browser")
_READER = ("import socket,sys\ns=socket.create_connection(('127.0.0.1',int(sys.argv[1])))\n"
           "s.sendall(b'GET /events HTTP/1.1\\r\\nHost: x\\r\\n\\r\\n')\n"
           "while s.recv(1<<20): pass\n")
_TEXTS = ("I got the job I interviewed for!", "But it means moving away from all my friends.",
          "Wait, they want me to start on Monday?", "My flight got cancelled and nobody will help me!")


def _free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _run(bundle: Path, condition: str, seconds: float, turn_every_s: float, frames: list[bytes]) -> dict[str, Any]:
    import psutil

    from ugotme.robot_client.link import LinkOptions, NativeLink

    fport, tport, vport = _free_ports(3)
    cmd = [sys.executable, "-m", "ugotme", "--log-level", "WARNING", "serve", "--bundle", str(bundle),
           "--frame-port", str(fport), "--turn-port", str(tport)]
    if condition != CONDITIONS[0]:
        cmd += ["--view", str(vport)]
    server = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    link = NativeLink(LinkOptions(frame_port=fport, turn_port=tport, timeout_s=120.0))
    reader: Optional[subprocess.Popen] = None
    stop = threading.Event()
    try:
        link.describe(timeout_s=300)
        if condition == CONDITIONS[2]:
            reader = subprocess.Popen([sys.executable, "-c", _READER, str(vport)])

        def stream() -> None:
            i, period, next_t = 0, 1 / 25.0, time.monotonic()
            while not stop.is_set():
                link.send_frame(frames[i % len(frames)], time.time(), "jpeg", 1280, 720)
                i += 1
                next_t += period
                stop.wait(max(0.0, next_t - time.monotonic()))

        camera = threading.Thread(target=stream, daemon=True)
        camera.start()
        time.sleep(3.0)  # steady state
        proc = psutil.Process(server.pid)
        cpu0, wall0, dec0 = sum(proc.cpu_times()[:2]), time.monotonic(), link.stats().frames_decoded
        server_ms: list[float] = []
        k = 0
        while time.monotonic() - wall0 < seconds:
            time.sleep(turn_every_s)
            now = time.time()
            reply = link.turn(_TEXTS[k % len(_TEXTS)], end=now, start=now - 2.0)
            server_ms.append(float(reply.timings.get("server_ms", 0.0)))
            k += 1
        cpu1, wall1, dec1 = sum(proc.cpu_times()[:2]), time.monotonic(), link.stats().frames_decoded
        stop.set()
        camera.join(5)
        p50, p95 = np.percentile(server_ms, [50, 95]) if server_ms else (0.0, 0.0)
        return {"condition": condition, "server_cores": (cpu1 - cpu0) / (wall1 - wall0),
                "decoded_fps": (dec1 - dec0) / (wall1 - wall0), "turns": len(server_ms),
                "turn_server_ms_p50": float(p50), "turn_server_ms_p95": float(p95),
                "load_1min_end": load_average()[0]}
    finally:
        stop.set()
        link.close()
        if reader is not None:
            reader.kill()
            reader.wait(10)
        server.terminate()
        server.wait(30)


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m ugotme.bench.view_cost", description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", type=Path, required=True)
    p.add_argument("--seconds", type=float, default=30.0, help="measured time per condition")
    p.add_argument("--turn-every", type=float, default=3.0, help="seconds between turns")
    p.add_argument("--rounds", type=int, default=1, help="repeat the three conditions (interleaved)")
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    frames = jpeg_frames(1280, 720, 50)
    rows = [_run(args.bundle, c, args.seconds, args.turn_every, frames)
            for _ in range(args.rounds) for c in CONDITIONS]
    sys.stdout.write("| condition | server CPU (cores) | frames decoded / s | turn server ms p50 / p95 (n) | "
                     "load (1 min) |\n|---|---:|---:|---:|---:|\n")
    for r in rows:
        sys.stdout.write(f"| {r['condition']} | {r['server_cores']:.2f} | {r['decoded_fps']:.1f} | "
                         f"{r['turn_server_ms_p50']:.0f} / {r['turn_server_ms_p95']:.0f} ({r['turns']}) | "
                         f"{r['load_1min_end']:.1f} |\n")
    if args.json:
        args.json.write_text(json.dumps({"machine": machine_info(), "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
