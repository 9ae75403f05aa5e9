"""Transport security: the bind policy, CurveZMQ key files and the ZAP authenticator.

Policy: the server binds 127.0.0.1 unless told otherwise; any other address needs CURVE (a server
key pair plus a folder of allowed client public keys) or an explicit ``insecure`` opt-in that is
logged as a warning.

Key folder layout written by ``ugotme keys --out DIR`` (ZeroMQ's text certificate format, as
``zmq.auth.create_certificates`` writes it; read back with ``zmq.auth.load_certificate``, a plain
text parser):

  DIR/server.key, DIR/server.key_secret       the server's pair (the secret stays on the server)
  DIR/clients/<name>.key                       public keys the server accepts
  DIR/client_secrets/<name>.key_secret         each client's pair (copy to that robot)
"""

from __future__ import annotations

import ipaddress
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator

from ugotme.errors import UGotMeError

log = logging.getLogger(__name__)

SERVER_NAME = "server"
CLIENTS_DIR = "clients"
CLIENT_SECRETS_DIR = "client_secrets"


class SecurityError(UGotMeError, ValueError):
    """A bind or key set-up that the security policy refuses, or unreadable key files."""


def is_loopback(host: str) -> bool:
    """True for localhost, 127.0.0.0/8 and ::1."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name or interface: not provably loopback


@dataclass(frozen=True)
class ServerCurve:
    """The server's CURVE key pair (Z85 bytes) and the folder of allowed client public keys."""

    public: bytes
    secret: bytes
    clients_dir: Path

    @classmethod
    def from_dir(cls, curve_dir: Path) -> "ServerCurve":
        curve_dir = Path(curve_dir)
        public, secret = _load(curve_dir / f"{SERVER_NAME}.key_secret", need_secret=True)
        clients = curve_dir / CLIENTS_DIR
        if not clients.is_dir() or not any(clients.glob("*.key")):
            raise SecurityError(f"{clients}: no allowed client public keys (*.key)")
        return cls(public, secret, clients)


@dataclass(frozen=True)
class ClientCurve:
    """A client's CURVE key pair and the server public key it expects."""

    public: bytes
    secret: bytes
    server_public: bytes

    @classmethod
    def from_dir(cls, curve_dir: Path, name: str = "robot") -> "ClientCurve":
        curve_dir = Path(curve_dir)
        public, secret = _load(curve_dir / CLIENT_SECRETS_DIR / f"{name}.key_secret", need_secret=True)
        server_public, _ = _load(curve_dir / f"{SERVER_NAME}.key", need_secret=False)
        return cls(public, secret, server_public)


def _load(path: Path, need_secret: bool) -> tuple[bytes, Optional[bytes]]:
    if not path.is_file():
        raise SecurityError(f"{path}: key file missing (run `ugotme keys --out DIR`)")
    try:
        public, secret = zmq.auth.load_certificate(str(path))
    except (OSError, ValueError) as exc:
        raise SecurityError(f"{path}: not a ZeroMQ certificate: {exc}") from exc
    if need_secret and not secret:
        raise SecurityError(f"{path}: holds no secret key")
    return public, secret


_NAME_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789-_.")


def check_client_name(name: str) -> str:
    """``name`` if it can name a client's key files (letters, digits, ``-``, ``_``, ``.``; not starting
    with ``.``), else SecurityError."""
    if not name or name.startswith(".") or not set(name) <= _NAME_CHARS:
        raise SecurityError(f"bad client name {name!r}: use letters, digits, '-', '_' or '.' (not first)")
    return name


def generate_keys(out: Path, clients: Sequence[str] = ("robot",)) -> list[Path]:
    """Write a server key pair and one pair per client name into ``out`` (layout above).
    Every name is checked and every target is known free before anything is written; a failure
    part-way removes what this call wrote (files, and folders it created). Refuses to overwrite
    existing keys. Returns the files written."""
    out = Path(out)
    for name in clients:
        check_client_name(name)
    if len(set(clients)) != len(clients):
        raise SecurityError(f"client names repeat: {sorted(clients)}")
    targets = [out / f"{SERVER_NAME}.key", out / f"{SERVER_NAME}.key_secret"]
    for name in clients:
        targets += [out / CLIENTS_DIR / f"{name}.key", out / CLIENT_SECRETS_DIR / f"{name}.key",
                    out / CLIENT_SECRETS_DIR / f"{name}.key_secret"]
    existing = [t for t in targets if t.exists()]
    if existing:
        raise SecurityError(f"{out}: keys already exist ({existing[0].name}); choose an empty folder")
    created = [d for d in (out, out / CLIENTS_DIR, out / CLIENT_SECRETS_DIR) if not d.exists()]
    written: list[Path] = []
    try:
        for d in (out / CLIENTS_DIR, out / CLIENT_SECRETS_DIR):
            d.mkdir(parents=True, exist_ok=True)
        written += [Path(p) for p in zmq.auth.create_certificates(str(out), SERVER_NAME)]
        for name in clients:
            public, secret = zmq.auth.create_certificates(str(out / CLIENT_SECRETS_DIR), name)
            written += [Path(secret), Path(public)]
            allowed = out / CLIENTS_DIR / Path(public).name
            shutil.copyfile(public, allowed)
            written.append(allowed)
        for path in written:
            if path.name.endswith(".key_secret"):
                path.chmod(0o600)
    except BaseException:
        for path in targets:
            path.unlink(missing_ok=True)
        for d in reversed(created):
            shutil.rmtree(d, ignore_errors=True)
        raise
    return written


def check_bind(host: str, curve: Optional[ServerCurve], insecure: bool) -> None:
    """Apply the bind policy; raises SecurityError when ``host`` is not loopback and neither CURVE
    keys nor ``insecure`` were given. Logs a warning for an insecure non-loopback bind."""
    if is_loopback(host) or curve is not None:
        return
    if not insecure:
        raise SecurityError(
            f"refusing to bind {host}: not loopback. Give CURVE keys (--curve-dir, made by "
            "`ugotme keys`) or pass --insecure to accept unauthenticated, unencrypted peers")
    log.warning("binding %s WITHOUT authentication or encryption (--insecure): anyone who can "
                "reach this address can stream frames and read replies", host)


def start_authenticator(context: zmq.Context, curve: ServerCurve) -> ThreadAuthenticator:
    """Start the ZAP handler that admits only the public keys in ``curve.clients_dir``."""
    auth = ThreadAuthenticator(context)
    auth.start()
    auth.configure_curve(domain="*", location=str(curve.clients_dir))
    return auth


def secure_server_socket(sock: zmq.Socket, curve: ServerCurve) -> None:
    sock.curve_secretkey = curve.secret
    sock.curve_publickey = curve.public
    sock.curve_server = True


def secure_client_socket(sock: zmq.Socket, curve: ClientCurve) -> None:
    sock.curve_secretkey = curve.secret
    sock.curve_publickey = curve.public
    sock.curve_serverkey = curve.server_public
