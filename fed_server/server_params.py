"""The fed_server node's own parameters, parsed and checked without ROS, and the core
built from them.

    params = ServerParams.from_params(flat)   # the cheap checks and the keys; ConfigError
    core = params.core(architecture, initial_weights)   # the model is the WMS's to build

``flat`` holds ROS-style names: ``fed.<field>`` for every :class:`FedConfig` field
(:data:`FED_PARAMS`) and the node's :data:`SERVER_PARAMS`. The initial model belongs to
the agent: the node reads it from a file as named arrays (fed_server/node.py
``initial_model``), which a launcher writes for a fresh agent
(``wms_scheduler.federated.server_initial_model``); the server builds no agent.
Every error is a ConfigError of one line naming the parameter and its value.
"""

from __future__ import annotations

import array
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fed_server.rounds import FedConfig, FedServerCore
from fed_server.signing import (
    ALLOW_LIST_FILE,
    AllowList,
    KeyFileError,
    SigningKey,
    load_allow_list,
    load_key,
)
from fed_server.weights import SERVER_SENDER, Architecture
from sim_warehouse.config import ConfigError, typed_param

FED_PARAMS = {f"fed.{k}": f.default for k, f in FedConfig.__dataclass_fields__.items()}
"""FedConfig as flat parameters, with its defaults"""
SERVER_PARAMS = {"warehouses": [1, 2, 3], "rounds": 0, "checkpoint": "", "keys_dir": ""}
"""the node's other parameters, with their defaults"""


@dataclass(frozen=True)
class ServerParams:
    """The server's parameters, checked, and its keys, loaded."""

    warehouses: tuple[int, ...]
    config: FedConfig
    rounds: int
    """rounds to run before the node exits 0; 0: no limit"""
    checkpoint: str
    """checkpoint file, resumed from when it exists and saved every round; "": none"""
    server_key: SigningKey | None
    """signs the global models; None (keys_dir empty): unsigned mode"""
    allow_list: AllowList | None
    """the warehouses' keys; None (keys_dir empty): digest checks only"""

    @classmethod
    def from_params(cls, params: Mapping) -> ServerParams:
        """From flat parameters (missing ones take their defaults); ConfigError."""
        p = {k: typed_param(params, k, d) for k, d in {**FED_PARAMS, **SERVER_PARAMS}.items()
             if not isinstance(d, list)}
        ids = check_warehouse_ids(params.get("warehouses", SERVER_PARAMS["warehouses"]))
        if p["rounds"] < 0:
            raise ConfigError(f"rounds: {p['rounds']!r}: out of range")
        try:
            config = FedConfig(**{k[len("fed."):]: p[k] for k in FED_PARAMS})
        except ValueError as e:  # aggregation.check_rule names the field without "fed."
            raise ConfigError(str(e) if str(e).startswith("fed.") else f"fed.{e}") from None
        server_key = allow_list = None
        if p["keys_dir"]:
            keys = Path(p["keys_dir"])
            try:
                server_key = load_key(keys / f"{SERVER_SENDER}.key", SERVER_SENDER)
                allow_list = load_allow_list(keys / ALLOW_LIST_FILE)
            except KeyFileError as e:
                raise ConfigError(f"keys_dir: {e}") from None
        return cls(tuple(ids), config, p["rounds"], p["checkpoint"], server_key, allow_list)

    def core(self, architecture: Architecture,
             initial_weights: Mapping[str, np.ndarray]) -> FedServerCore:
        """The server's core holding ``initial_weights`` as version 0, resumed from the
        checkpoint when it exists (its directory made when not); ConfigError."""
        try:
            core = FedServerCore(self.warehouses, architecture, self.config,
                                 initial_weights=initial_weights, allow_list=self.allow_list,
                                 server_key=self.server_key)
        except ValueError as e:
            raise ConfigError(str(e) if str(e).startswith("fed.") else f"warehouses: {e}") \
                from None
        if self.checkpoint and Path(self.checkpoint).exists():
            try:
                core.load(self.checkpoint)
            except ValueError as e:
                raise ConfigError(f"checkpoint: {e}") from None
        elif self.checkpoint:
            try:  # now rather than failing at the end of round 0
                Path(self.checkpoint).parent.mkdir(parents=True, exist_ok=True)
            except OSError as e:
                raise ConfigError(f"checkpoint: {self.checkpoint!r}: {e.strerror}") from None
        return core


def check_warehouse_ids(ids) -> list[int]:
    """The ``warehouses`` parameter as a list of ids; ConfigError unless it is a non-empty
    list of ints that fit FedRound's uint16."""
    if not isinstance(ids, list | tuple | array.array) or len(ids) == 0:
        raise ConfigError(f"warehouses: {ids!r}: expected a non-empty list of warehouse ids")
    ids = list(ids)
    if not all(isinstance(m, int) and not isinstance(m, bool) and 0 <= m < 2**16 for m in ids):
        raise ConfigError(f"warehouses: {ids!r}: expected ids in [0, 65535] (FedRound uint16)")
    return ids
