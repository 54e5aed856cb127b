"""``./wms keys``: Ed25519 keys of the federation (see :mod:`fed_server.signing`).

    ./wms keys create warehouse_1 warehouse_2 fed_server [--dir DIR] [--force]
    ./wms keys list [--dir DIR] [--json]
    ./wms keys revoke warehouse_2 [--dir DIR]
"""

from __future__ import annotations

import argparse
import json
import stat
import sys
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
from wms_tools import workspace

PROG = "wms keys"
DEFAULT_DIR = workspace.ROOT / "keys"

EPILOG = f"""\
Names: warehouse_<m> (a WMS; its key signs its updates) or {SERVER_SENDER} (signs the
global model). Files in DIR (default: keys/ in the workspace, ignored by git):
    <name>.key       private key, PKCS#8 PEM, mode 0600 (looser modes are refused on load)
    <name>.pub       public key, one line '<name> <key_id> <base64 Ed25519 key>'
    {ALLOW_LIST_FILE}     the server's allow-list, lines as in .pub: `create` adds each
                     warehouse key, `revoke` removes a warehouse's keys; add a key made
                     elsewhere by appending its .pub line
The key id is the first 16 hex digits of sha256 of the raw public key. The server reads
{ALLOW_LIST_FILE} and its own .key; a WMS reads its .key and {SERVER_SENDER}.pub.

`create` refuses to replace an existing key unless --force; a replaced warehouse key
leaves the allow-list with it. `list` shows every key in DIR and on the allow-list.

Exit status: 0 ok, 2 bad usage or a bad name, key file or allow-list, 1 a file error.
"""


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=workspace.COMMANDS["keys"],
                                epilog=EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="action", required=True, metavar="{create,list,revoke}")
    dir_help = f"key directory (default: {DEFAULT_DIR})"
    c = sub.add_parser("create", help="make a key pair per name")
    c.add_argument("names", nargs="+", metavar="NAME")
    c.add_argument("--dir", type=Path, default=DEFAULT_DIR, help=dir_help)
    c.add_argument("--force", action="store_true", help="replace existing keys of these names")
    ls = sub.add_parser("list", help="the keys in the directory and on the allow-list")
    ls.add_argument("--dir", type=Path, default=DEFAULT_DIR, help=dir_help)
    ls.add_argument("--json", action="store_true", help="one JSON object")
    r = sub.add_parser("revoke", help="remove a warehouse's keys from the allow-list")
    r.add_argument("names", nargs="+", metavar="NAME")
    r.add_argument("--dir", type=Path, default=DEFAULT_DIR, help=dir_help)
    return p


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


def _table(inv: dict) -> str:
    if not inv["keys"]:
        return f"no keys in {inv['dir']} (./wms keys create warehouse_1 ... fed_server)"
    head = ("name", "key id", "private", "allowed")
    rows = [head]
    for r in inv["keys"]:
        private = "-" if r["private"] is None else "yes"
        allowed = "-" if r["name"] == SERVER_SENDER and not r["allowed"] else (
            "yes" if r["allowed"] else "no")
        rows.append((r["name"], r["key_id"] or "?", private, allowed))
    width = [max(len(row[i]) for row in rows) for i in range(len(head))]
    out = ["  ".join(c.ljust(w) for c, w in zip(row, width)).rstrip() for row in rows]
    for r in inv["keys"]:
        out += [f"problem: {r['name']}: {p}" for p in r["problems"]]
    out.append(f"allow-list: {inv['allow_list']}")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:           # --help (0) or a usage error (2, already printed)
        return exc.code if isinstance(exc.code, int) else 2
    try:
        if args.action == "create":
            print("\n".join(create(args.dir, args.names, args.force)))
        elif args.action == "revoke":
            print("\n".join(revoke(args.dir, args.names)))
        else:
            if args.dir.exists() and not args.dir.is_dir():
                raise KeyFileError(f"{args.dir}: not a directory")
            inv = inventory(args.dir)
            print(json.dumps(inv, indent=2) if args.json else _table(inv))
    except (KeyFileError, FileExistsError) as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"{PROG}: {exc.filename or args.dir}: {exc.strerror}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

