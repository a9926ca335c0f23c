"""Addresses and keys of the network transport: ``tcp://HOST:PORT`` endpoints checked
(:func:`parse_endpoint`), and CurveZMQ keypairs made (:func:`keygen`) and loaded for a
student (:class:`ClientKeys`) or a teacher (:class:`ServerKeys`), with errors naming the
option or file at fault."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from connav.errors import ConnavError

_HOST = r"(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9](?:[A-Za-z0-9.-]*[A-Za-z0-9])?|\*)"
_ENDPOINT = re.compile(rf"tcp://{_HOST}:(?P<port>\d{{1,5}}|\*)")
_KEY_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")
_Z85_KEY_CHARS = 40  # a Curve25519 key in Z85 text


def parse_endpoint(text: str, what: str = "--teacher", bind: bool = False) -> str:
    """``tcp://HOST:PORT`` checked, or :class:`ConnavError` naming ``what``. To bind, HOST may
    be ``*`` (every interface) and PORT ``0`` or ``*`` (a free port, returned as ``*``)."""
    m = _ENDPOINT.fullmatch(text.strip()) if isinstance(text, str) else None
    if m is None:
        raise ConnavError(
            f"{what} must be tcp://HOST:PORT (e.g. tcp://127.0.0.1:5555), got {text!r}"
        )
    host, port = m["host"], m["port"]
    if host == "*" and not bind:
        raise ConnavError(f"{what}: a client connects to a host, not '*', got {text!r}")
    if port in ("*", "0"):
        if not bind:
            raise ConnavError(f"{what}: port must be 1..65535, got {text!r}")
        port = "*"
    elif not 1 <= int(port) <= 65535:
        raise ConnavError(f"{what}: port must be 1..65535 (0 to bind a free one), got {text!r}")
    return f"tcp://{host}:{port}"


# --------------------------------------------------------------------------- keys


def keygen(folder: Path, name: str) -> tuple[Path, Path]:
    """A new CurveZMQ keypair: ``FOLDER/NAME.key`` (public, to hand out) and
    ``FOLDER/NAME.key_secret`` (both keys, readable by the owner only). Never overwrites."""
    if not _KEY_NAME.fullmatch(name):
        raise ConnavError(f"--name must be letters, digits, '_', '-' or '.', got {name!r}")
    import zmq.auth

    folder = Path(folder)
    public, secret = folder / f"{name}.key", folder / f"{name}.key_secret"
    for p in (public, secret):
        if p.exists():
            raise ConnavError(f"{p} exists already; choose another --name or folder")
    folder.mkdir(parents=True, exist_ok=True)
    made_public, made_secret = (Path(p) for p in zmq.auth.create_certificates(folder, name))
    made_secret.chmod(0o600)  # pyzmq leaves it as the umask makes it
    return made_public, made_secret


def _load_key_file(path: Path, what: str, secret: bool) -> tuple[bytes, bytes | None]:
    import zmq.auth

    p = Path(path)
    if not p.is_file():
        raise ConnavError(f"{what}: key file not found: {p}")
    try:
        pub, sec = zmq.auth.load_certificate(p)
    except (OSError, ValueError) as exc:
        raise ConnavError(f"{what}: {p} is not a key file of connav proxy keygen: {exc}") from None
    if len(pub) != _Z85_KEY_CHARS or (sec is not None and len(sec) != _Z85_KEY_CHARS):
        raise ConnavError(f"{what}: {p} holds a malformed key (Z85, 40 characters)")
    if secret and sec is None:
        raise ConnavError(f"{what}: {p} holds no secret key (give the NAME.key_secret file)")
    return pub, sec


@dataclass(frozen=True)
class ClientKeys:
    """A student's CurveZMQ keys: the teacher's public key and the student's own pair."""

    server_public: bytes
    public: bytes
    secret: bytes

    @staticmethod
    def load(
        teacher_key: Path,
        client_key: Path,
        what: tuple[str, str] = ("--teacher-key", "--client-key"),
    ) -> ClientKeys:
        server_public, _ = _load_key_file(teacher_key, what[0], secret=False)
        public, secret = _load_key_file(client_key, what[1], secret=True)
        assert secret is not None
        return ClientKeys(server_public, public, secret)


@dataclass(frozen=True)
class ServerKeys:
    """The teacher's CurveZMQ keypair and the folder of the students' allowed public keys."""

    public: bytes
    secret: bytes
    allow_dir: Path

    @staticmethod
    def load(key: Path, allow: Path) -> ServerKeys:
        public, secret = _load_key_file(key, "--key", secret=True)
        assert secret is not None
        folder = Path(allow)
        if not folder.is_dir():
            raise ConnavError(f"--allow: folder not found: {folder}")
        if not any(folder.glob("*.key")):
            raise ConnavError(
                f"--allow: no public keys (*.key) in {folder}: no student could connect"
            )
        for p in folder.glob("*.key"):
            _load_key_file(p, "--allow", secret=False)
        return ServerKeys(public, secret, folder)
