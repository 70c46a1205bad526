"""The h5py side of redm's dataset readers and writer (``src/datasets.rs``).

redm embeds this file in its binary. It only moves arrays between HDF5 and numpy; every check
(keys, shapes, dims, NaN/Inf, episode boundaries) is done in Rust so that one place words the
errors. h5py is used because no system HDF5 library is installed and the venv already has it.

Float arrays come back as C-contiguous float32, flags as bool, each under its HDF5 path.
"""

import json
import math
import os

import h5py
import numpy as np


def _dataset(obj, key):
    if not isinstance(obj, h5py.Dataset):
        raise ValueError(f"key `{key}` is a group, expected an array (redm reads flat Box spaces only)")
    return obj[()]


def _floats(obj, key):
    a = np.asarray(_dataset(obj, key))
    if a.dtype.kind not in "fiub":
        raise ValueError(f"key `{key}` has dtype {a.dtype}, expected numbers")
    return np.ascontiguousarray(a, dtype=np.float32)


def _flags(obj, key):
    a = np.asarray(_dataset(obj, key))
    if a.dtype.kind not in "fiub":
        raise ValueError(f"key `{key}` has dtype {a.dtype}, expected booleans or numbers")
    return np.ascontiguousarray(a != 0)


def _scalar(value):
    """An HDF5 scalar or attribute as a JSON value (None for arrays and non-finite floats)."""
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, np.ndarray):
        if value.shape != ():
            return None
        value = value[()]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, (bool, int, float, str)):
        return value
    return None


def _metadata(f):
    """Scalar datasets and attributes under ``metadata/`` and the file's root attributes."""
    meta = {k: _scalar(v) for k, v in f.attrs.items()}
    if "metadata" in f and isinstance(f["metadata"], h5py.Group):
        group = f["metadata"]
        meta.update({k: _scalar(v) for k, v in group.attrs.items()})

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset) and obj.shape == ():
                meta[name] = _scalar(obj[()])

        group.visititems(visit)
    return json.dumps({k: v for k, v in meta.items() if v is not None})


def is_minari(path):
    with h5py.File(path, "r") as f:
        return any(k.startswith("episode_") for k in f.keys())


FLOAT_KEYS = ("observations", "actions", "next_observations", "rewards")
FLAG_KEYS = ("terminals", "timeouts")


def read_d4rl(path):
    """(arrays by key, metadata JSON) of a D4RL-layout file; absent keys are simply missing."""
    with h5py.File(path, "r") as f:
        arrays = {k: _floats(f[k], k) for k in FLOAT_KEYS if k in f}
        arrays.update({k: _flags(f[k], k) for k in FLAG_KEYS if k in f})
        return arrays, _metadata(f)


def _episode_id(name):
    suffix = name[len("episode_"):]
    if not suffix.isdigit():
        raise ValueError(f"group `{name}`: expected `episode_<number>`")
    return int(suffix)


def read_minari(path):
    """([(group name, arrays by key)] in episode order, metadata JSON) of a Minari main_data.hdf5."""
    with h5py.File(path, "r") as f:
        names = sorted((k for k in f.keys() if k.startswith("episode_")), key=_episode_id)
        episodes = []
        for name in names:
            group = f[name]
            if not isinstance(group, h5py.Group):
                raise ValueError(f"key `{name}` is an array, expected an episode group")
            arrays = {}
            for key in ("observations", "actions", "rewards"):
                if key in group:
                    arrays[key] = _floats(group[key], f"{name}/{key}")
            for key in ("terminations", "truncations"):
                if key in group:
                    arrays[key] = _flags(group[key], f"{name}/{key}")
            episodes.append((name, arrays))
        return episodes, _metadata(f)


def write_d4rl(path, arrays, metadata_json):
    """Writes a D4RL-layout file atomically (temporary file, then rename).

    ``metadata/<key>`` holds one scalar dataset per metadata entry, as D4RL's own files do.
    """
    tmp = f"{path}.tmp{os.getpid()}"
    try:
        with h5py.File(tmp, "w") as f:
            for key, value in arrays.items():
                f.create_dataset(key, data=value)
            group = f.create_group("metadata")
            for key, value in json.loads(metadata_json).items():
                if isinstance(value, str):
                    group.create_dataset(key, data=value, dtype=h5py.string_dtype())
                elif value is not None:
                    group.create_dataset(key, data=value)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
