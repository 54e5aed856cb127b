"""The federation's key files: create, revoke and list Ed25519 keys and the server's
allow-list in a directory (see :mod:`fed_server.signing`). ``./wms keys`` is the command
line around it; ``./wms launch`` and ``./wms demo`` make a run's keys with :func:`create`.
"""

from __future__ import annotations

import stat
from pathlib import Path

from fed_server.signing import (
    ALLOW_LIST_FILE,
    AllowList,
    KeyFileError,
    SigningKey,
    key_paths,
    load_allow_list,
    load_key,
    load_public_key,
    save_allow_list,
    save_key,
)
from fed_server.weights import SERVER_SENDER, parse_sender
from wms_tools.launch import workspace

DEFAULT_DIR = workspace.ROOT / "keys"


def _check_names(names: list[str]) -> None:
    for name in names:
        if name != SERVER_SENDER and parse_sender(name) is None:
            raise KeyFileError(f"name {name!r}: expected warehouse_<m> or {SERVER_SENDER}")
    if len(set(names)) != len(names):
        raise KeyFileError(f"names {names}: a name is given twice")


def _allow_list(directory: Path) -> AllowList:
    path = directory / ALLOW_LIST_FILE
    return load_allow_list(path) if path.exists() else AllowList()


def create(directory: Path, names: list[str], force: bool) -> list[str]:
    """Make and save the keys; the lines to print. Every name is checked before any file
    is written, so a refused call leaves the directory as it was."""
    _check_names(names)
    allowed = _allow_list(directory)
    if not force:
        for name in names:
            if any(p.exists() for p in key_paths(directory, name)):
                raise FileExistsError(f"{key_paths(directory, name)[0]}: a key named {name} "
                                      "exists (--force replaces it)")
    lines, keys = [], []
    for name in names:
        key = SigningKey.generate(name)
        priv, pub = save_key(key, directory, overwrite=force)
        keys.append(key)
        lines.append(f"created {name}: key id {key.key_id}, {priv} (0600), {pub}")
    warehouse_keys = [k.public for k in keys if k.name != SERVER_SENDER]
    if warehouse_keys:
        replaced = {k.name for k in warehouse_keys}
        kept = [v for v in allowed.values() if v.name not in replaced]
        save_allow_list(AllowList(kept + warehouse_keys), directory / ALLOW_LIST_FILE)
        lines.append(f"allow-list {directory / ALLOW_LIST_FILE}: "
                     f"{', '.join(k.name for k in warehouse_keys)} added")
    return lines


def revoke(directory: Path, names: list[str]) -> list[str]:
    _check_names(names)
    path = directory / ALLOW_LIST_FILE
    allowed = _allow_list(directory)
    gone = [v for v in allowed.values() if v.name in names]
    if not gone:
        raise KeyFileError(f"{path}: no key of {', '.join(names)} on the allow-list")
    save_allow_list(AllowList([v for v in allowed.values() if v.name not in names]), path)
    return [f"revoked {v.name} key {v.key_id} from {path}" for v in gone]


def inventory(directory: Path) -> dict:
    """Every key of the directory and of its allow-list: the --json object."""
    allowed = _allow_list(directory)
    rows: dict[str, dict] = {}
    names = sorted({p.stem for p in directory.glob("*.key")}
                   | {p.stem for p in directory.glob("*.pub")})
    for name in names:
        priv, pub = key_paths(directory, name)
        row = {"name": name, "key_id": None, "private": None, "public": None, "problems": []}
        if priv.exists():
            row["private"] = str(priv)
            try:
                key_id = load_key(priv).key_id
                row["key_id"] = key_id
                mode = stat.S_IMODE(priv.stat().st_mode)
                row["private_mode"] = f"{mode:04o}"
            except KeyFileError as exc:
                row["problems"].append(str(exc))
        if pub.exists():
            row["public"] = str(pub)
            try:
                pk = load_public_key(pub)
                if row["key_id"] is not None and pk.key_id != row["key_id"]:
                    row["problems"].append(f"{pub} holds key {pk.key_id}, {priv} {row['key_id']}")
                row["key_id"] = row["key_id"] or pk.key_id
            except KeyFileError as exc:
                row["problems"].append(str(exc))
        row["allowed"] = row["key_id"] in allowed
        rows[row["key_id"] or f"?{name}"] = row
    for key_id, v in allowed.items():
        if key_id not in rows:  # made elsewhere: only its public key is here
            rows[key_id] = {"name": v.name, "key_id": key_id, "private": None, "public": None,
                            "problems": [], "allowed": True}
    return {"dir": str(directory), "allow_list": str(directory / ALLOW_LIST_FILE),
            "keys": sorted(rows.values(), key=lambda r: (r["name"], r["key_id"] or ""))}
