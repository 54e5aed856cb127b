"""Ed25519 keys for application-level authentication of the federation's messages.

DDS Security is not available in our Fast DDS build, so each warehouse signs its updates
with its own key and the server signs the global model (``cryptography``'s Ed25519). What
is signed is the message digest, as ASCII hex (:mod:`fed_server.weights`); the digest
covers every field but the header, so a valid signature vouches for all of them.

Files of a key directory (``./wms keys`` makes them; default ``keys/``, git-ignored):

    <name>.key       private key, PKCS#8 PEM, unencrypted, mode 0600 (refused if looser)
    <name>.pub       the public key as one allow-list line
    allowed_keys     the server's allow-list: the warehouses whose updates it accepts

An allow-list line is ``<name> <key_id> <public key, base64 of the 32 raw bytes>``; ``#``
starts a comment. ``key_id`` is the first 16 hex digits of sha256 of the raw public key;
a line whose id does not match its key is refused (a copy error shows at load time). A
name may have several keys (rotation); a key belongs to exactly one name, and the server
accepts an update only when the key's name is the update's sender.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import os
import re
import stat
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

ALLOW_LIST_FILE = "allowed_keys"
KEY_ID_HEX = 16
_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}")


class KeyFileError(ValueError):
    """A key or allow-list file that cannot be used; the message names the file and why."""


def check_name(name: str) -> str:
    """A key's name (its owner: "warehouse_<m>" or "fed_server"); also the file stem."""
    if not _NAME.fullmatch(name):
        raise KeyFileError(f"key name {name!r}: use letters, digits, '_', '.', '-' (at most 64, "
                           "not starting with '.' or '-')")
    return name


def _raw(public: Ed25519PublicKey) -> bytes:
    return public.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


def key_id_of(public: Ed25519PublicKey) -> str:
    """Short id of a public key: the first 16 hex digits of sha256 of its raw bytes."""
    return hashlib.sha256(_raw(public)).hexdigest()[:KEY_ID_HEX]


@dataclass(frozen=True)
class VerifyKey:
    """A public key with its owner's name."""

    name: str
    public: Ed25519PublicKey

    @property
    def key_id(self) -> str:
        return key_id_of(self.public)

    def verify(self, digest: str, signature: bytes) -> bool:
        """True when ``signature`` is this key's signature of ``digest``."""
        try:
            self.public.verify(bytes(signature), digest.encode("ascii"))
        except (InvalidSignature, ValueError, UnicodeEncodeError):
            return False
        return True

    def line(self) -> str:
        """This key as an allow-list line."""
        return f"{self.name} {self.key_id} {base64.b64encode(_raw(self.public)).decode()}"

    @classmethod
    def parse(cls, line: str) -> VerifyKey:
        """The inverse of :meth:`line`; KeyFileError naming what is wrong."""
        fields = line.split()
        if len(fields) != 3:
            raise KeyFileError(f"expected '<name> <key_id> <base64 key>', got {len(fields)} fields")
        name, key_id, b64 = fields
        check_name(name)
        try:
            raw = base64.b64decode(b64, validate=True)
            public = Ed25519PublicKey.from_public_bytes(raw)
        except (binascii.Error, ValueError):
            raise KeyFileError(f"{name}: not a base64 Ed25519 public key (32 bytes)") from None
        key = cls(name, public)
        if key.key_id != key_id:
            raise KeyFileError(f"{name}: key id {key_id} does not match its key ({key.key_id})")
        return key


@dataclass(frozen=True)
class SigningKey:
    """A private key with its owner's name."""

    name: str
    private: Ed25519PrivateKey

    @classmethod
    def generate(cls, name: str) -> SigningKey:
        return cls(check_name(name), Ed25519PrivateKey.generate())

    @property
    def public(self) -> VerifyKey:
        return VerifyKey(self.name, self.private.public_key())

    @property
    def key_id(self) -> str:
        return key_id_of(self.private.public_key())

    def sign(self, digest: str) -> bytes:
        """Ed25519 signature (64 bytes) of the digest's ASCII hex."""
        return self.private.sign(digest.encode("ascii"))


class AllowList(Mapping[str, VerifyKey]):
    """The keys the server accepts, by key id."""

    def __init__(self, keys: list[VerifyKey] | tuple[VerifyKey, ...] = ()):
        self._keys: dict[str, VerifyKey] = {}
        for k in keys:
            if k.key_id in self._keys:
                raise KeyFileError(f"key {k.key_id} is listed twice "
                                   f"({self._keys[k.key_id].name}, {k.name})")
            self._keys[k.key_id] = k

    def __getitem__(self, key_id: str) -> VerifyKey:
        return self._keys[key_id]

    def __iter__(self) -> Iterator[str]:
        return iter(self._keys)

    def __len__(self) -> int:
        return len(self._keys)

    def names(self) -> set[str]:
        return {k.name for k in self._keys.values()}

    def text(self) -> str:
        """The allow-list file's text."""
        return "".join(k.line() + "\n" for k in self._keys.values())


# Files --------------------------------------------------------------------------------
def key_paths(directory: str | os.PathLike, name: str) -> tuple[Path, Path]:
    """(private, public) file of key ``name`` in ``directory``."""
    d = Path(directory)
    return d / f"{check_name(name)}.key", d / f"{name}.pub"


def _write(path: Path, text: str, mode: int, overwrite: bool) -> None:
    """Write with ``mode`` from the first byte on (never briefly world-readable)."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    try:
        with os.fdopen(fd, "w") as f:
            os.fchmod(f.fileno(), mode)  # the umask may have taken bits we want
            f.write(text)
        if overwrite:
            os.replace(tmp, path)
        else:
            os.link(tmp, path)  # fails if path exists: no silent overwrite of a key
            tmp.unlink()
    finally:
        if tmp.exists():
            tmp.unlink()


def save_key(key: SigningKey, directory: str | os.PathLike, *,
             overwrite: bool = False) -> tuple[Path, Path]:
    """Write ``<name>.key`` (0600) and ``<name>.pub``; FileExistsError unless overwrite."""
    priv_path, pub_path = key_paths(directory, key.name)
    Path(directory).mkdir(mode=0o700, parents=True, exist_ok=True)  # as ~/.ssh
    if not overwrite and (priv_path.exists() or pub_path.exists()):
        raise FileExistsError(f"{priv_path}: a key named {key.name} exists")
    pem = key.private.private_bytes(serialization.Encoding.PEM,
                                    serialization.PrivateFormat.PKCS8,
                                    serialization.NoEncryption()).decode()
    _write(priv_path, pem, 0o600, overwrite)
    _write(pub_path, key.public.line() + "\n", 0o644, overwrite)
    return priv_path, pub_path


def load_key(path: str | os.PathLike, name: str | None = None) -> SigningKey:
    """A private key file; its name is the file stem unless given. KeyFileError when it
    is missing, readable by group or others (as ssh refuses), or not an Ed25519 PEM key."""
    path = Path(path)
    try:
        mode = path.stat().st_mode
        data = path.read_bytes()
    except OSError as exc:
        raise KeyFileError(f"{path}: {exc.strerror}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise KeyFileError(f"{path}: private key readable by others (mode "
                           f"{stat.S_IMODE(mode):04o}); chmod 600 it")
    try:
        private = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError):
        raise KeyFileError(f"{path}: not an unencrypted PEM private key") from None
    if not isinstance(private, Ed25519PrivateKey):
        raise KeyFileError(f"{path}: not an Ed25519 key")
    return SigningKey(check_name(name if name is not None else path.stem), private)


def load_public_key(path: str | os.PathLike) -> VerifyKey:
    """A ``<name>.pub`` file (one allow-list line), e.g. the server's key for a client."""
    keys = load_allow_list(path)
    if len(keys) != 1:
        raise KeyFileError(f"{path}: expected one key, found {len(keys)}")
    return next(iter(keys.values()))


def load_allow_list(path: str | os.PathLike) -> AllowList:
    """An allow-list file; KeyFileError with ``file:line`` on the first bad line."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise KeyFileError(f"{path}: {getattr(exc, 'strerror', None) or exc}") from None
    keys = []
    for n, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        try:
            keys.append(VerifyKey.parse(line))
        except KeyFileError as exc:
            raise KeyFileError(f"{path}:{n}: {exc}") from None
    try:
        return AllowList(keys)
    except KeyFileError as exc:
        raise KeyFileError(f"{path}: {exc}") from None


def save_allow_list(keys: AllowList, path: str | os.PathLike) -> None:
    """Write an allow-list file (replacing it atomically)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _write(path, "# fed_wms allow-list: <name> <key_id> <base64 Ed25519 public key>\n"
           + keys.text(), 0o644, overwrite=True)
