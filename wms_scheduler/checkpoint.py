"""The WMS's checkpoint files: a nested state as one state file of sim_warehouse.state_file.

A state here is what PPO.state_dict() and the learners build: dicts (str or int keys),
lists, tuples, None, bools, ints, floats, strings, numpy arrays and scalars, torch tensors.
:func:`save` keeps every array and tensor as a named array of the file and the rest as its
JSON document, where an array stands as {"__array__": name} (tensors "__tensor__", numpy
scalars "__scalar__"), a tuple as {"__tuple__": [...]} and a dict with int keys as
{"__items__": [[key, value], ...]}; :func:`load` gives back the same types and values, so
a resumed run goes on bit for bit. Nothing is pickled, so loading runs no code.

torch is imported only where a tensor is met: ``load(path, tensors="numpy")`` gives the
tensors as numpy arrays and loads no torch (the fed_server reads a model's weights so).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping

import numpy as np

from sim_warehouse import state_file

FORMAT = "fed_wms checkpoint"
VERSION = 1
_TAGS = ("__array__", "__tensor__", "__scalar__", "__tuple__", "__items__")


def save(path: str | os.PathLike, state: Mapping) -> None:
    """Write `state` atomically; TypeError naming the place of a value it cannot hold."""
    arrays: dict[str, np.ndarray] = {}
    doc = _encode(dict(state), "", arrays)
    state_file.save(path, {"format": FORMAT, "version": VERSION, "state": doc}, arrays)


def load(path: str | os.PathLike, *, tensors: str = "torch") -> dict:
    """The state of a :func:`save` file; ValueError of one line, starting with the quoted
    path, when it is missing, empty, damaged or not a checkpoint of this format.
    tensors: "torch" gives back torch tensors, "numpy" numpy arrays (no torch loaded)."""
    if tensors not in ("torch", "numpy"):
        raise ValueError(f"tensors: {tensors!r}: expected 'torch' or 'numpy'")
    meta, arrays = state_file.load(path)
    where = repr(str(path))
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise ValueError(f"{where}: not a fed_wms checkpoint (format {meta.get('format')!r} "
                         f"version {meta.get('version')!r})")
    try:
        state = _decode(meta["state"], arrays, tensors == "torch")
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise ValueError(f"{where}: damaged checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(state, dict):
        raise ValueError(f"{where}: damaged checkpoint (its state is no dict)")
    return state


def _encode(x, where: str, arrays: dict[str, np.ndarray]):
    def keep(tag: str, a: np.ndarray) -> dict:
        name = f"{len(arrays)}:{where}"   # unique by the index, readable by the place
        arrays[name] = a
        return {tag: name}

    torch = sys.modules.get("torch")   # not loaded: the state holds no tensor
    if torch is not None and isinstance(x, torch.Tensor):
        return keep("__tensor__", x.detach().cpu().numpy())
    if isinstance(x, np.ndarray):
        return keep("__array__", x)
    if isinstance(x, np.generic):
        return keep("__scalar__", np.asarray(x))
    if x is None or isinstance(x, bool | int | float | str):
        return x
    if isinstance(x, tuple):
        return {"__tuple__": [_encode(v, f"{where}/{i}", arrays) for i, v in enumerate(x)]}
    if isinstance(x, list):
        return [_encode(v, f"{where}/{i}", arrays) for i, v in enumerate(x)]
    if isinstance(x, dict):
        if all(isinstance(k, str) and not k.startswith("__") for k in x):
            return {k: _encode(v, f"{where}/{k}", arrays) for k, v in x.items()}
        if all(isinstance(k, str | int) and not isinstance(k, bool) for k in x):
            return {"__items__": [[k, _encode(v, f"{where}/{k}", arrays)] for k, v in x.items()]}
    raise TypeError(f"checkpoint: {where or '/'}: cannot store a {type(x).__name__}")


def _decode(x, arrays: Mapping[str, np.ndarray], as_tensors: bool):
    if isinstance(x, list):
        return [_decode(v, arrays, as_tensors) for v in x]
    if not isinstance(x, dict):
        return x
    if len(x) == 1 and next(iter(x)) in _TAGS:
        ((tag, value),) = x.items()
        if tag == "__tensor__":
            if not as_tensors:
                return np.array(arrays[value])
            import torch

            return torch.from_numpy(np.array(arrays[value]))
        if tag == "__array__":
            return arrays[value]
        if tag == "__scalar__":
            return arrays[value][()]
        if tag == "__tuple__":
            return tuple(_decode(v, arrays, as_tensors) for v in value)
        return {k: _decode(v, arrays, as_tensors) for k, v in value}   # __items__
    return {k: _decode(v, arrays, as_tensors) for k, v in x.items()}
