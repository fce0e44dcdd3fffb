"""Checkpoints: the whole state of a run in one HDF5 file, written atomically.

The layout is generic, so that no particle method has to know about it:

- ``/sim``: every attribute of the simulation object (``vars(sim)``) that is a numpy
  array, a number, a bool, a string, ``None`` or a dict of those (and of lists of
  numbers), plus, one level down, the attributes of the mpsflow helper objects it holds
  (the neighbour list with its CSR arrays and the positions of its last build, the
  wall guard and its counter, ...). Configuration objects (the case, pydantic models)
  and lists of objects are construction-time data and are rebuilt from the case.
- ``/runner``: the time loop's counters (frame number, next output and probe times,
  dt extremes, probe series, PVD entries, the byte length of probes.csv).
- ``/rng``: the state of numpy's global random generator (pyamg draws from it).
- attributes: format, version, the resolved case as TOML text, step, time.

:func:`restore_simulation` overwrites the attributes of a simulation freshly built from
the same case, so that the next step is the step the interrupted run would have taken,
bit for bit. Arrays that were one object when saved (``sim.pressure`` is
``sim.pressure_temporal`` after an MPS step) are one object again after the restore.

Files are written to a temporary name beside the target, flushed to disk and renamed
(:func:`mpsflow.io.atomic.atomic_path`): a run killed at any moment leaves the previous
checkpoint complete.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from ..errors import CaseError
from .atomic import atomic_path

FORMAT = "mpsflow-checkpoint"
VERSION = 1
NAME = "checkpoint.h5"  # the last complete state of a run, in its output folder
FAILED_NAME = "failed_state.h5"  # the state at a SimulationError, for inspection

_MAX_DEPTH = 2  # the simulation and the helper objects it holds


class CheckpointError(CaseError):
    """A checkpoint that cannot be read or does not fit the case (exit 2)."""


# ----------------------------------------------------------------------------- encoding

def _is_config(obj) -> bool:
    try:
        from pydantic import BaseModel
    except ImportError:  # pragma: no cover
        return False
    return isinstance(obj, BaseModel)


def _is_helper(obj) -> bool:
    """An mpsflow object whose attributes are state (the neighbour list, the wall guard, ...)."""
    mod = type(obj).__module__ or ""
    return mod.startswith("mpsflow.") and hasattr(obj, "__dict__") and not _is_config(obj) and not isinstance(obj, type)


def _number_list_dtype(values: list):
    """The dtype that holds a list of Python numbers exactly, or None when it cannot."""
    if all(isinstance(v, bool) for v in values):
        return np.bool_
    if all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        return np.int64 if all(-2**63 <= v < 2**63 for v in values) else None
    if all(isinstance(v, float) for v in values):
        return np.float64
    return None


def _safe_name(name) -> bool:
    return isinstance(name, str) and name not in ("", ".", "..") and "/" not in name


_META = "__checkpoint_meta__"  # per group: a JSON dataset with the scalars, aliases and list names


def _scalar(value):
    """[tag, JSON value] for a scalar we keep exactly, or None. (JSON floats round-trip exactly.)"""
    if value is None:
        return ["none", None]
    if isinstance(value, bool):
        return ["bool", value]
    if isinstance(value, int):
        return ["int", value] if -2**63 <= value < 2**63 else None
    if isinstance(value, float):
        return ["float", value]
    if isinstance(value, str):
        return ["str", value]
    if isinstance(value, np.generic) and value.dtype.kind in "biuf":
        return [f"np:{value.dtype.str}", value.item()]
    if isinstance(value, list) and value and all(isinstance(v, str) for v in value):
        return ["strlist", list(value)]
    return None


def _write_group(group: h5py.Group, items, seen: dict, path: str, depth: int, kind: str, cls: str = "") -> None:
    """Store ``items`` ((name, value) pairs) in ``group``: arrays and number lists as datasets,
    scalars in the group's JSON meta, dicts and helper objects as subgroups; the rest is skipped."""
    meta = {"kind": kind, "class": cls, "scalars": {}, "aliases": {}, "lists": [], "skipped": []}
    for name, value in items:
        if not _safe_name(name) or name == _META or _is_config(value):
            continue
        p = f"{path}/{name}"
        if isinstance(value, np.ndarray) and value.dtype.kind in "biufc":
            if id(value) in seen:  # the same array under another name
                meta["aliases"][name] = seen[id(value)]
            else:
                seen[id(value)] = p
                group.create_dataset(name, data=value)
            continue
        sc = _scalar(value)
        if sc is not None:
            meta["scalars"][name] = sc
            continue
        if isinstance(value, list) and (dt := _number_list_dtype(value)) is not None:
            group.create_dataset(name, data=np.asarray(value, dtype=dt))
            meta["lists"].append(name)
            continue
        if isinstance(value, dict):
            _write_group(group.create_group(name), value.items(), seen, p, depth, "dict")
            continue
        if depth < _MAX_DEPTH and _is_helper(value):
            _write_group(group.create_group(name), vars(value).items(), seen, p, depth + 1, "object",
                         f"{type(value).__module__}.{type(value).__qualname__}")
            continue
        meta["skipped"].append(name)  # construction-time data, rebuilt from the case
    group.create_dataset(_META, data=json.dumps(meta), dtype=h5py.string_dtype())


def _write_object(group: h5py.Group, obj, seen: dict, path: str, depth: int) -> None:
    _write_group(group, vars(obj).items(), seen, path, depth, "object",
                 f"{type(obj).__module__}.{type(obj).__qualname__}")


def _unscalar(tag: str, v):
    if tag == "none":
        return None
    if tag in ("bool", "int", "float", "str"):
        return {"bool": bool, "int": int, "float": float, "str": str}[tag](v)
    if tag == "strlist":
        return [str(x) for x in v]
    if tag.startswith("np:"):
        return np.dtype(tag[3:]).type(v)
    raise CheckpointError(f"checkpoint scalar of unknown type {tag!r}")


def _read_value(group: h5py.Group):
    """The decoded tree of a group: (kind, {name: entry}, class) with entries ("array", a),
    ("alias", path), ("value", v) or a subgroup's tree."""
    meta = json.loads(group[_META].asstr()[()])
    items: dict = {}
    for name, (tag, v) in meta["scalars"].items():
        items[name] = ("value", _unscalar(tag, v))
    for name, target in meta["aliases"].items():
        items[name] = ("alias", target)
    lists = set(meta["lists"])
    for name, node in group.items():
        if name == _META:
            continue
        if isinstance(node, h5py.Group):
            items[name] = _read_value(node)
        elif name in lists:
            items[name] = ("value", node[()].tolist())
        else:
            items[name] = ("array", node[()])
    return (meta["kind"], items, meta["class"])


def _plain(tree) -> Any:
    """A decoded group as plain Python (the runner's data)."""
    if len(tree) == 3:
        return {k: _plain(v) for k, v in tree[1].items()}
    if tree[0] == "alias":
        raise CheckpointError("unexpected alias in the runner's data")
    return tree[1]


# ----------------------------------------------------------------------------- files

@dataclass
class Checkpoint:
    """A checkpoint read back: the resolved case text, the runner's data and the simulation tree."""
    path: Path
    case_text: str
    step: int
    time: float
    runner: dict
    sim_tree: dict
    rng: tuple | None
    attrs: dict = field(default_factory=dict)


def write_checkpoint(path: str | os.PathLike, sim, runner: dict, case_text: str) -> Path:
    """Write the state of ``sim`` and the runner's data ``runner`` (a dict of plain values)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = FORMAT
            f.attrs["version"] = VERSION
            from .. import __version__

            f.attrs["mpsflow_version"] = __version__
            f.attrs["class"] = f"{type(sim).__module__}.{type(sim).__qualname__}"
            f.attrs["step"] = int(getattr(sim, "step_count", 0))
            f.attrs["time"] = float(getattr(sim, "time", 0.0))
            f.create_dataset("case_toml", data=case_text, dtype=h5py.string_dtype())
            g = f.create_group("sim")
            _write_object(g, sim, {}, "", 1)
            _write_group(f.create_group("runner"), runner.items(), {}, "runner", _MAX_DEPTH, "dict")
            state = np.random.get_state(legacy=True)
            if isinstance(state, tuple) and state[0] == "MT19937":
                rg = f.create_group("rng")
                rg.create_dataset("keys", data=state[1])
                rg.attrs["pos"], rg.attrs["has_gauss"], rg.attrs["cached_gaussian"] = state[2], state[3], state[4]
        with open(tmp, "rb+") as fh:  # on disk before the rename (a crash keeps the old one)
            os.fsync(fh.fileno())
    return path


def read_checkpoint(path: str | os.PathLike) -> Checkpoint:
    """Read a checkpoint; :class:`CheckpointError` (one line) if it is missing or unreadable."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint {str(path)!r}; start the run again without --resume")
    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("format") != FORMAT:
                raise CheckpointError(f"checkpoint {str(path)!r}: not an mpsflow checkpoint")
            if int(f.attrs.get("version", -1)) != VERSION:
                raise CheckpointError(f"checkpoint {str(path)!r}: format version {f.attrs.get('version')} "
                                      f"(this mpsflow reads version {VERSION})")
            sim_tree = _read_value(f["sim"])[1]
            runner = _plain(_read_value(f["runner"]))
            rng = None
            if "rng" in f:
                rg = f["rng"]
                rng = ("MT19937", rg["keys"][()], int(rg.attrs["pos"]), int(rg.attrs["has_gauss"]),
                       float(rg.attrs["cached_gaussian"]))
            attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
            return Checkpoint(path=path, case_text=f["case_toml"].asstr()[()], step=int(attrs["step"]),
                              time=float(attrs["time"]), runner=runner, sim_tree=sim_tree, rng=rng, attrs=attrs)
    except CheckpointError:
        raise
    except (OSError, KeyError, ValueError, TypeError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise CheckpointError(f"checkpoint {str(path)!r} is unreadable: {msg}") from None


# ----------------------------------------------------------------------------- restoring

def restore_simulation(sim, ck: Checkpoint) -> None:
    """Overwrite the state of ``sim`` (built from the checkpoint's case) with the saved one.

    Raises :class:`CheckpointError` if the checkpoint was written by another method or its
    particle arrays do not have the shapes of this case's.
    """
    cls = f"{type(sim).__module__}.{type(sim).__qualname__}"
    if ck.attrs.get("class") != cls:
        raise CheckpointError(f"checkpoint {str(ck.path)!r} holds a {ck.attrs.get('class')} state, "
                              f"the case builds a {cls}")
    # top-level arrays must keep their shapes: a different spacing or tank gives another model
    for name, entry in sorted(ck.sim_tree.items(), key=lambda kv: kv[0] not in ("pos", "u")):
        cur = getattr(sim, name, None)
        if entry[0] == "array" and isinstance(cur, np.ndarray) and cur.shape != entry[1].shape:
            raise CheckpointError(
                f"checkpoint {str(ck.path)!r} does not fit the case: sim.{name} has shape {entry[1].shape} "
                f"in the checkpoint and {cur.shape} for the case (were particles.* or tank.* changed?)")
    # every attribute path saved as an array, and the objects the fresh simulation has there
    arrays: dict[str, np.ndarray] = {}
    owners: dict[str, tuple] = {}
    aliases: dict[str, str] = {}
    _collect(sim, ck.sim_tree, "", arrays, owners, aliases)
    fresh_users: dict[int, set] = {}
    for p, (obj, name) in owners.items():
        cur = getattr(obj, name, None)
        if isinstance(cur, np.ndarray):
            fresh_users.setdefault(id(cur), set()).add(p)
    # the paths that share one saved array (it and its aliases)
    groups: dict[str, list] = {p: [p] for p in arrays}
    for p, target in aliases.items():
        if target not in groups:
            raise CheckpointError(f"checkpoint {str(ck.path)!r}: alias {p} of a missing entry {target}")
        groups[target].append(p)
    for p, members in groups.items():
        saved = arrays[p]
        curs = [getattr(*owners[m], None) for m in members]
        c0 = curs[0]
        in_place = (isinstance(c0, np.ndarray) and all(c is c0 for c in curs) and c0.shape == saved.shape
                    and c0.dtype == saved.dtype and c0.flags.writeable
                    and fresh_users.get(id(c0), set()) <= set(members))
        if in_place:  # keeps references other objects hold to this array valid
            c0[...] = saved
        else:
            obj = np.array(saved, copy=True)
            for m in members:
                setattr(*owners[m], obj)


def _collect(obj, tree: dict, prefix: str, arrays, owners, aliases) -> None:
    """Restore scalars and dicts of ``obj`` now; gather its arrays for :func:`restore_simulation`."""
    for name, entry in tree.items():
        path = f"{prefix}/{name}"
        kind = entry[0]
        if kind == "array":
            arrays[path] = entry[1]
            owners[path] = (obj, name)
        elif kind == "alias":
            aliases[path] = entry[1]
            owners[path] = (obj, name)
        elif kind == "value":
            setattr(obj, name, entry[1])
        elif kind == "dict":
            cur = getattr(obj, name, None)
            if isinstance(cur, dict):  # refilled in place: whoever holds it sees the saved values
                cur.clear()
            else:
                cur = {}
                setattr(obj, name, cur)
            _fill_dict(cur, entry[1], path, arrays, owners, aliases)
        elif kind == "object":
            cur = getattr(obj, name, None)
            cls = f"{type(cur).__module__}.{type(cur).__qualname__}"
            if cur is None or cls != entry[2]:
                raise CheckpointError(f"checkpoint holds a {entry[2]} at sim{path}, the case builds {cls}")
            _collect(cur, entry[1], path, arrays, owners, aliases)
        else:
            raise CheckpointError(f"checkpoint entry sim{path}: unknown kind {kind!r}")


class _DictSlot:
    """Lets a dict entry be restored like an attribute (``setattr(slot, key, value)``)."""

    def __init__(self, d: dict):
        self.__dict__["_d"] = d

    def __setattr__(self, key, value):
        self._d[key] = value

    def __getattr__(self, key):
        return self._d.get(key)


def _fill_dict(out: dict, items: dict, path: str, arrays, owners, aliases) -> None:
    slot = _DictSlot(out)
    for k, entry in items.items():
        kind = entry[0]
        if kind == "value":
            out[k] = entry[1]
        elif kind == "dict":
            out[k] = {}
            _fill_dict(out[k], entry[1], f"{path}/{k}", arrays, owners, aliases)
        elif kind == "array":
            out[k] = entry[1]
            arrays[f"{path}/{k}"] = entry[1]
            owners[f"{path}/{k}"] = (slot, k)
        elif kind == "alias":
            aliases[f"{path}/{k}"] = entry[1]
            owners[f"{path}/{k}"] = (slot, k)
        else:
            raise CheckpointError(f"checkpoint entry sim{path}/{k}: unexpected {kind!r} inside a dict")


def same_state(a, b) -> list[str]:
    """Names of the saved attributes that differ between two simulations (tests, debugging)."""
    import io

    diffs: list[str] = []
    bufs = []
    for sim in (a, b):
        buf = io.BytesIO()
        with h5py.File(buf, "w") as f:
            _write_object(f.create_group("sim"), sim, {}, "", 1)
            bufs.append(_read_value(f["sim"])[1])
    _diff(bufs[0], bufs[1], "", diffs)
    return diffs


def _diff(x: dict, y: dict, prefix: str, out: list) -> None:
    for k in sorted(set(x) | set(y)):
        p = f"{prefix}.{k}" if prefix else k
        if k not in x or k not in y:
            out.append(p)
            continue
        ex, ey = x[k], y[k]
        if ex[0] != ey[0]:
            out.append(p)
        elif ex[0] in ("dict", "object"):
            _diff(ex[1], ey[1], p, out)
        elif ex[0] == "array":
            if ex[1].shape != ey[1].shape or ex[1].dtype != ey[1].dtype or ex[1].tobytes() != ey[1].tobytes():
                out.append(p)
        elif ex[0] == "value" and not (ex[1] == ey[1] or (ex[1] != ex[1] and ey[1] != ey[1])):
            out.append(p)
