"""Signatures, key files and allow-lists, the client's check of the global model, ./wms keys."""

from __future__ import annotations

import dataclasses
import json
import os
import stat

import numpy as np
import pytest

from fed_server.client import FedClient, check_announcement, check_global, make_update
from fed_server.client_rounds import ClientRounds
from fed_server.rounds import FedConfig, FedServerCore
from fed_server.signing import (
    AllowList,
    KeyFileError,
    SigningKey,
    VerifyKey,
    key_id_of,
    load_allow_list,
    load_key,
    load_public_key,
    save_key,
)
from fed_server.weights import Architecture, ModelWeights
from wms_tools.cli import keys as cmd_keys

ARCH = Architecture("test:v1", (("w", (2, 2)), ("b", (2,))))
SERVER = SigningKey.generate("fed_server")


def weights(value: float = 1.0, sender: str = "fed_server", round_: int = 1) -> ModelWeights:
    arrays = {"w": np.full((2, 2), value), "b": np.arange(2.0)}
    return ModelWeights.from_arrays(arrays, sender=sender, round=round_, sample_count=3,
                                    architecture_id=ARCH.id)


def code(rejection) -> str | None:
    return None if rejection is None else rejection.code


# Keys -------------------------------------------------------------------------------------
def test_sign_and_verify():
    key, other = SigningKey.generate("warehouse_1"), SigningKey.generate("warehouse_1")
    msg = weights(sender="warehouse_1").signed(key)
    assert msg.key_id == key.key_id and len(msg.signature) == 64
    assert key.public.verify(msg.digest, msg.signature)             # good
    assert not other.public.verify(msg.digest, msg.signature)       # wrong key
    tampered = weights(2.0, sender="warehouse_1")
    assert not key.public.verify(tampered.digest, msg.signature)    # other data
    assert not key.public.verify(msg.digest, b"")                   # unsigned
    assert not key.public.verify(msg.digest, msg.signature[:-1] + bytes([msg.signature[-1] ^ 1]))
    assert key.key_id != other.key_id and len(key.key_id) == 16


def test_key_files_round_trip_with_private_mode_0600(tmp_path):
    key = SigningKey.generate("warehouse_3")
    priv, pub = save_key(key, tmp_path / "keys")
    assert stat.S_IMODE(priv.stat().st_mode) == 0o600
    assert stat.S_IMODE((tmp_path / "keys").stat().st_mode) == 0o700
    loaded = load_key(priv)
    assert loaded.name == "warehouse_3" and loaded.key_id == key.key_id
    assert loaded.sign("ab") == key.sign("ab")  # Ed25519 is deterministic
    assert load_public_key(pub).key_id == key.key_id
    with pytest.raises(FileExistsError):
        save_key(SigningKey.generate("warehouse_3"), tmp_path / "keys")
    assert load_key(priv).key_id == key.key_id  # the refused save changed nothing
    os.chmod(priv, 0o640)
    with pytest.raises(KeyFileError, match="readable by others .*0640.*chmod 600"):
        load_key(priv)


@pytest.mark.parametrize("text, match", [
    ("warehouse_1 0123\n", "expected '<name> <key_id> <base64 key>', got 2 fields"),
    ("warehouse_1 0123456789abcdef !!!!\n", "not a base64 Ed25519"),
    ("warehouse_1 0123456789abcdef AAAA\n", "not a base64 Ed25519"),
    ("-bad 0123456789abcdef AAAA\n", "key name '-bad'"),
])
def test_bad_allow_list_lines_name_file_and_line(tmp_path, text, match):
    path = tmp_path / "allowed_keys"
    path.write_text("# comment\n\n" + text)
    with pytest.raises(KeyFileError, match=f"allowed_keys:3: .*{match}"):
        load_allow_list(path)


def test_allow_list_checks_ids_and_duplicates(tmp_path):
    k1, k2 = SigningKey.generate("warehouse_1"), SigningKey.generate("warehouse_2")
    path = tmp_path / "allowed_keys"
    path.write_text(k1.public.line() + "  # note\n" + k2.public.line() + "\n")
    allowed = load_allow_list(path)
    assert set(allowed) == {k1.key_id, k2.key_id} and allowed.names() == {"warehouse_1",
                                                                         "warehouse_2"}
    name, _, b64 = k1.public.line().split()
    path.write_text(f"{name} {k2.key_id} {b64}\n")
    with pytest.raises(KeyFileError, match="does not match its key"):
        load_allow_list(path)
    path.write_text(k1.public.line() + "\n" + k1.public.line() + "\n")
    with pytest.raises(KeyFileError, match="listed twice"):
        load_allow_list(path)
    with pytest.raises(KeyFileError, match="No such file"):
        load_allow_list(tmp_path / "missing")
    assert VerifyKey.parse(k1.public.line()).key_id == key_id_of(k1.private.public_key())


# The server: signature cases --------------------------------------------------------------
def _server(allowed: list[SigningKey]) -> FedServerCore:
    core = FedServerCore([1, 2], ARCH, FedConfig(m_bar=2),
                         allow_list=AllowList([k.public for k in allowed]))
    core.start_round(0.0)
    return core


def test_server_signature_cases():
    k1, k2 = SigningKey.generate("warehouse_1"), SigningKey.generate("warehouse_2")
    stranger = SigningKey.generate("warehouse_1")
    up = weights(sender="warehouse_1", round_=0)
    core = _server([k1, k2])
    assert code(core.receive(up.sealed(), 1.0)) == "unsigned"
    assert code(core.receive(up.signed(stranger), 1.0)) == "unknown_key"
    assert code(core.receive(up.signed(k2), 1.0)) == "key_mismatch"
    forged = dataclasses.replace(up.signed(k1), signature=stranger.sign(up.digest))
    assert code(core.receive(forged, 1.0)) == "bad_signature"
    tampered = dataclasses.replace(up.signed(k1), data=up.data + 1)
    assert code(core.receive(tampered, 1.0)) == "digest"
    assert code(core.receive(up.signed(k1), 1.0)) is None                  # good
    assert core.status()["rejected"] == {
        **dict.fromkeys(core.status()["rejected"], 0), "unsigned": 1, "unknown_key": 1,
        "key_mismatch": 1, "bad_signature": 1, "digest": 1}


# The client: the global model -------------------------------------------------------------
def test_check_global_cases():
    good = weights().signed(SERVER)
    impostor = SigningKey.generate("fed_server")
    assert check_global(good, ARCH, SERVER.public) is None
    assert code(check_global(good.sealed(), ARCH, SERVER.public)) == "unsigned"
    assert code(check_global(weights().signed(impostor), ARCH, SERVER.public)) == "unknown_key"
    forged = dataclasses.replace(good, signature=impostor.sign(good.digest))
    assert code(check_global(forged, ARCH, SERVER.public)) == "bad_signature"
    tampered = dataclasses.replace(good, data=good.data * 2)
    assert code(check_global(tampered, ARCH, SERVER.public)) == "digest"
    w1 = weights(sender="warehouse_1").signed(SigningKey.generate("warehouse_1"))
    assert code(check_global(w1, ARCH, SERVER.public)) == "sender"
    assert code(check_global(good, ARCH, SERVER.public, min_round=2)) == "stale_round"
    other = Architecture("test:v2", ARCH.tensors)
    assert code(check_global(good, other, SERVER.public)) == "architecture"
    big = dataclasses.replace(good, data=np.zeros(50000)).signed(SERVER)
    assert code(check_global(big, ARCH, SERVER.public)) == "oversized"
    nan = weights(np.nan).signed(SERVER)
    assert code(check_global(nan, ARCH, SERVER.public)) == "non_finite"
    # the server's key checks whatever its .pub file named it
    renamed = VerifyKey("server_key", SERVER.public.public)
    assert check_global(good, ARCH, renamed) is None


def test_fed_client_keeps_the_newest_version():
    client = FedClient(1, ARCH, server_key=SERVER.public)
    v1, v2 = weights(round_=1).signed(SERVER), weights(2.0, round_=2).signed(SERVER)
    assert client.accept_global(v1) is None and client.version == 1
    assert code(client.accept_global(v1)) == "stale_round"   # a replay or a repeat
    assert client.accept_global(v2) is None and client.version == 2
    assert code(client.accept_global(v1)) == "stale_round" and client.version == 2
    assert client.rejected["stale_round"] == 2


# The client: the round announcement -----------------------------------------------------
def test_check_announcement_cases():
    core = FedServerCore([1, 2, 3], ARCH, FedConfig(m_bar=2), server_key=SERVER)
    good, now = core.start_round(1000.0), 1000.5   # signed with the server's key
    impostor = SigningKey.generate("fed_server")
    assert check_announcement(good, SERVER.public, now) is None
    assert code(check_announcement(good.sealed(), SERVER.public, now)) == "unsigned"
    far = dataclasses.replace(good, round=10**6)
    assert code(check_announcement(far.signed(impostor), SERVER.public, now)) == "unknown_key"
    assert code(check_announcement(far, SERVER.public, now)) == "digest"   # altered in transit
    forged = dataclasses.replace(good, signature=impostor.sign(good.digest))
    assert code(check_announcement(forged, SERVER.public, now)) == "bad_signature"
    # a global model's signature does not sign an announcement (another digest domain)
    g = weights().signed(SERVER)
    lifted = dataclasses.replace(good, digest=g.digest, signature=g.signature)
    assert code(check_announcement(lifted, SERVER.public, now)) == "digest"
    # out of range: refused even when the server's key signed it
    for change, want in [({"selected": ()}, "selected"), ({"selected": (2, 1)}, "selected"),
                         ({"selected": (1, 1)}, "selected"), ({"local_epochs": 0}, "local_epochs"),
                         ({"local_epochs": 10**9}, "local_epochs"),
                         ({"aggregation": "max"}, "aggregation"),
                         ({"deadline": now - 0.001}, "deadline"),
                         ({"deadline": now + 86400.5}, "deadline")]:
        bad = dataclasses.replace(good, **change).signed(SERVER)
        assert code(check_announcement(bad, SERVER.public, now)) == want, change
    # unsigned mode: the digest is still checked
    unsigned = good.sealed()
    assert check_announcement(unsigned, None, now) is None
    assert code(check_announcement(dataclasses.replace(unsigned, round=5), None, now)) == "digest"


def test_fed_client_takes_signed_announcements_that_are_news_and_counts_the_rest():
    core = FedServerCore([1, 2], ARCH, FedConfig(m_bar=2), server_key=SERVER,
                         initial_weights={"w": np.zeros((2, 2)), "b": np.zeros(2)})
    client, rounds = FedClient(1, ARCH, server_key=SERVER.public), ClientRounds(1)
    assert client.accept_global(core.global_weights) is None and client.version == 0
    round0 = core.start_round(10.0)
    assert client.check_round(round0, rounds, 11.0) is None
    rounds.announce(round0)
    assert code(client.check_round(round0, rounds, 12.0)) == "stale_round"   # a replay
    forged = dataclasses.replace(round0, round=10**6)
    assert code(client.check_round(forged, rounds, 12.0)) == "digest"
    core.finish_round(100.0)   # no update came: the version stays 0, round 1 comes
    round1 = core.start_round(100.0)
    assert client.check_round(round1, rounds, 101.0) is None
    rounds.announce(round1)
    assert {k: n for k, n in client.rejected_rounds.items() if n} == {"stale_round": 1,
                                                                       "digest": 1}


def test_make_update_refuses_another_warehouses_key():
    with pytest.raises(ValueError, match="key 'warehouse_2' cannot sign for warehouse_1"):
        make_update({}, ARCH.id, 1, 0, 10, SigningKey.generate("warehouse_2"))


# ./wms keys ---------------------------------------------------------------------------------
def run_keys(capsys, *argv) -> tuple[int, str, str]:
    rc = cmd_keys.main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_keys_create_list_revoke(tmp_path, capsys):
    d = tmp_path / "keys"
    rc, out, _ = run_keys(capsys, "create", "warehouse_1", "warehouse_2", "fed_server", "--dir", d)
    assert rc == 0 and "allow-list" in out
    for name in ("warehouse_1", "warehouse_2", "fed_server"):
        assert stat.S_IMODE((d / f"{name}.key").stat().st_mode) == 0o600
    allowed = load_allow_list(d / "allowed_keys")
    assert allowed.names() == {"warehouse_1", "warehouse_2"}   # the server's key is not one
    # keys made by the command work end to end: server accepts, client checks
    k1, server_key = load_key(d / "warehouse_1.key"), load_key(d / "fed_server.key")
    core = FedServerCore([1, 2], ARCH, FedConfig(m_bar=2), allow_list=allowed,
                         server_key=server_key)
    core.start_round(0.0)
    assert core.receive(weights(sender="warehouse_1", round_=0).signed(k1), 1.0) is None
    res = core.finish_round(60.0)
    assert check_global(res.global_weights, ARCH, load_public_key(d / "fed_server.pub")) is None

    rc, out, _ = run_keys(capsys, "list", "--dir", d, "--json")
    inv = json.loads(out)
    rows = {r["name"]: r for r in inv["keys"]}
    assert rc == 0 and set(rows) == {"warehouse_1", "warehouse_2", "fed_server"}
    assert rows["warehouse_1"]["key_id"] == k1.key_id and rows["warehouse_1"]["allowed"]
    assert not rows["fed_server"]["allowed"] and rows["warehouse_2"]["private_mode"] == "0600"

    rc, out, _ = run_keys(capsys, "revoke", "warehouse_2", "--dir", d)
    assert rc == 0 and load_allow_list(d / "allowed_keys").names() == {"warehouse_1"}
    rc, out, _ = run_keys(capsys, "list", "--dir", d)
    assert rc == 0 and k1.key_id in out and "warehouse_2" in out


def test_keys_force_replaces_the_key_on_the_allow_list(tmp_path, capsys):
    d = tmp_path / "k"
    run_keys(capsys, "create", "warehouse_1", "--dir", d)
    old = load_key(d / "warehouse_1.key").key_id
    rc, _, err = run_keys(capsys, "create", "warehouse_1", "--dir", d)
    assert rc == 2 and "exists (--force replaces it)" in err and err.count("\n") == 1
    assert load_key(d / "warehouse_1.key").key_id == old
    assert run_keys(capsys, "create", "warehouse_1", "--dir", d, "--force")[0] == 0
    new = load_key(d / "warehouse_1.key").key_id
    assert new != old and set(load_allow_list(d / "allowed_keys")) == {new}


def test_keys_list_shows_a_key_made_elsewhere_and_problems(tmp_path, capsys):
    d = tmp_path / "k"
    run_keys(capsys, "create", "warehouse_1", "--dir", d)
    remote = SigningKey.generate("warehouse_7")
    with open(d / "allowed_keys", "a") as f:
        f.write(remote.public.line() + "\n")
    os.chmod(d / "warehouse_1.key", 0o644)
    rc, out, _ = run_keys(capsys, "list", "--dir", d)
    assert rc == 0 and remote.key_id in out and "problem: warehouse_1" in out


@pytest.mark.parametrize("argv, message", [
    (["create", "wh1"], "name 'wh1': expected warehouse_<m> or fed_server"),
    (["create", "warehouse_1", "warehouse_1"], "given twice"),
    (["revoke", "warehouse_5"], "no key of warehouse_5"),
    (["list", "--dir", "FILE"], "not a directory"),
])
def test_keys_bad_input_is_one_line_exit_2(tmp_path, capsys, argv, message):
    (tmp_path / "FILE").write_text("")
    argv = [str(tmp_path / "FILE") if a == "FILE" else a for a in argv]
    if "--dir" not in argv:
        argv += ["--dir", str(tmp_path / "k")]
    rc, _, err = run_keys(capsys, *argv)
    assert rc == 2 and message in err and err.count("\n") == 1
    assert not (tmp_path / "k" / "wh1.key").exists()


def test_keys_bad_allow_list_is_exit_2(tmp_path, capsys):
    d = tmp_path / "k"
    d.mkdir()
    (d / "allowed_keys").write_text("garbage\n")
    rc, _, err = run_keys(capsys, "list", "--dir", d)
    assert rc == 2 and "allowed_keys:1" in err
    assert run_keys(capsys, "--help")[0] == 0
    assert run_keys(capsys)[0] == 2
