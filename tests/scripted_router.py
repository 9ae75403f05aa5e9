"""A stand-in native server for robot-client tests: a ROUTER on 127.0.0.1 (free port) whose
replies are scripted per request, so a test can send corrupt replies before (or instead of) the
right one. Runs on its own thread; stops by itself when closed (bounded polls)."""

from __future__ import annotations

import threading
from collections import deque
from typing import Callable, Optional

import zmq

from ugotme.wire import protocol as P

# request -> the reply bodies to send for it (each a list of parts), in order
NEUTRAL = "Chat Expressions.dir/Chat_G2_Neutral.project"
Script = Callable[[P.Message], list[list[bytes]]]


class ScriptedRouter:
    def __init__(self) -> None:
        self._context = zmq.Context()
        self._router = self._context.socket(zmq.ROUTER)
        self._router.linger = 0
        self._router.bind("tcp://127.0.0.1:*")
        self.port = int(self._router.getsockopt_string(zmq.LAST_ENDPOINT).rsplit(":", 1)[1])
        self._pull = self._context.socket(zmq.PULL)  # the frame port: frames are drained and counted
        self._pull.linger = 0
        self._pull.bind("tcp://127.0.0.1:*")
        self.frame_port = int(self._pull.getsockopt_string(zmq.LAST_ENDPOINT).rsplit(":", 1)[1])
        self.scripts: deque[Script] = deque()
        self.frames = 0
        self.requests: list[P.Message] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="scripted-router", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        poller = zmq.Poller()
        poller.register(self._router, zmq.POLLIN)
        poller.register(self._pull, zmq.POLLIN)
        while not self._stop.is_set():
            events = dict(poller.poll(20))
            if self._pull in events:
                self._pull.recv_multipart()
                self.frames += 1
            if self._router in events:
                identity, *body = self._router.recv_multipart()
                msg = P.decode(body)
                self.requests.append(msg)
                script: Optional[Script] = self.scripts.popleft() if self.scripts else None
                for reply in (script(msg) if script else [correct_reply(msg)]):
                    self._router.send_multipart([identity, *reply])

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self._router.close(linger=0)
        self._pull.close(linger=0)
        self._context.term()


def correct_reply(msg: P.Message) -> list[bytes]:
    """A well-formed reply to ``msg`` (a turn gets a neutral answer)."""
    rid = getattr(msg, "id", 0)
    if isinstance(msg, P.Turn):
        return P.TurnReply(id=rid, engine_turn=1, probabilities={"neutral": 1.0}, used_faces=False,
                           face_frames=0, frames_in_window=0, frames_skipped=0, from_robot=msg.from_robot,
                           bundle_version="scripted", untrained_components=[], timings={},
                           emotion=None if msg.from_robot else "neutral",
                           expression=None if msg.from_robot else NEUTRAL).to_frames()
    if isinstance(msg, P.UtteranceStart):
        return P.UtteranceStarted(rid).to_frames()
    if isinstance(msg, P.Reset):
        return P.ResetDone(rid).to_frames()
    return P.Error(P.ERR_UNKNOWN_TYPE, "not scripted", rid).to_frames()
