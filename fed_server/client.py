"""The WMS side of the federation: build and sign a local update, check a global model.

    client = FedClient(m, Architecture.of(arrays, architecture_id), key=load_key(...),
                       server_key=load_public_key("keys/fed_server.pub"))
    # /fed/round: if m in announcement.selected, train Omega local epochs, then
    update = client.make_update(arrays, announcement.round, sample_count)   # publish
    # /fed/global_weights:
    if client.accept_global(msg) is None:
        ...  # load msg.arrays() into the model

``arrays`` are the named tensors the model shares (for the PPO agent,
:mod:`wms_scheduler.agent_weights`); when to send and which global to wait for is
:mod:`fed_server.client_rounds`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from fed_server.signing import SigningKey, VerifyKey
from fed_server.validation import (
    REJECTION_CODES,
    Rejection,
    check_authentic,
    check_model,
    default_max_bytes,
)
from fed_server.weights import SERVER_SENDER, Architecture, ModelWeights, warehouse_sender


def make_update(arrays: Mapping[str, np.ndarray], architecture_id: str, warehouse_id: int,
                round: int, sample_count: int, key: SigningKey | None) -> ModelWeights:
    """Named arrays as warehouse ``warehouse_id``'s update for ``round``, digested and,
    with a key, signed. ValueError when the key is another's."""
    sender = warehouse_sender(warehouse_id)
    if key is not None and key.name != sender:
        raise ValueError(f"key {key.name!r} cannot sign for {sender} (the server would refuse "
                         "it: key_mismatch)")
    msg = ModelWeights.from_arrays(arrays, sender=sender, round=round,
                                   sample_count=sample_count, architecture_id=architecture_id)
    return msg.signed(key) if key is not None else msg


def check_global(msg: ModelWeights, architecture: Architecture, server_key: VerifyKey | None,
                 *, min_round: int = 0, max_bytes: int | None = None) -> Rejection | None:
    """The first reason to refuse a global model, or None to load it.

    Checks in order: oversized (``max_bytes`` None: one model plus 64 KiB), sender
    (must be "fed_server"), unsigned / unknown_key / digest / bad_signature against
    ``server_key`` (None: digest only), stale_round (version below ``min_round``: pass the
    version you hold + 1 to refuse replays of old models), architecture, tensors,
    non_finite.
    """
    def no(code: str, text: str) -> Rejection:
        return Rejection(code, text, msg.sender, msg.round)

    limit = default_max_bytes(architecture) if max_bytes is None else max_bytes
    if msg.nbytes() > limit:
        return no("oversized", f"{msg.nbytes()} bytes, limit {limit}")
    if msg.sender != SERVER_SENDER:
        return no("sender", f"global weights from {msg.sender[:100]!r}, not {SERVER_SENDER}")
    # bound to the sender whatever the .pub file called it: only this key may sign
    keys = None if server_key is None else {
        server_key.key_id: VerifyKey(SERVER_SENDER, server_key.public)}
    found = check_authentic(msg, keys, no)
    if found is not None:
        return found
    if msg.round < min_round:
        return no("stale_round", f"version {msg.round}, already at {min_round - 1}")
    return check_model(msg, architecture)


@dataclass
class FedClient:
    """One warehouse's federation state: its key, the server's key, the version it holds."""

    warehouse_id: int
    architecture: Architecture
    key: SigningKey | None = None
    """signs this warehouse's updates; None sends them unsigned"""
    server_key: VerifyKey | None = None
    """checks the global models; None checks their digest only"""
    version: int | None = None
    """version of the last global model accepted"""
    rejected: dict[str, int] = field(default_factory=lambda: dict.fromkeys(REJECTION_CODES, 0))

    def make_update(self, arrays: Mapping[str, np.ndarray], round: int,
                    sample_count: int) -> ModelWeights:
        return make_update(arrays, self.architecture.id, self.warehouse_id, round,
                           sample_count, self.key)

    def accept_global(self, msg: ModelWeights) -> Rejection | None:
        """check_global against the held version (a repeat of it is stale); None: accepted
        and the version advanced; the caller loads ``msg.arrays()`` into its agent."""
        floor = 0 if self.version is None else self.version + 1
        rejection = check_global(msg, self.architecture, self.server_key, min_round=floor)
        if rejection is not None:
            self.rejected[rejection.code] += 1
            return rejection
        self.version = msg.round
        return None
