"""Jitted programs whose traces persist on disk, so a second run neither traces nor compiles them.

The persistent compilation cache (``jax_compilation_cache_dir``) spares XLA's compile, but every
process still traces and lowers each program before it can look the compiled one up: for the
built-in default mission ~15 s of the flight alone on a 2-core CPU. A :class:`Program` exports its
function once per input signature (:mod:`jax.export`: the lowered StableHLO and the output tree)
into ``<compile cache dir>/uavjax-programs`` and later processes call the stored export, whose
compiled executable the compilation cache then holds. Cold and warm runs call the same exported
program, so they give the same bits.

A stored program is found by a digest of everything its trace depended on: the caller's ``key``
(the static config and whatever else the function closes over), the input tree with its static
data, shapes, dtypes and device, every file of this package (sources, shipped weights), and the versions
of jax, jaxlib, mujoco, mujoco-mjx, flax and numpy. Calls whose inputs span several devices or processes, and
functions jax cannot export, run as a plain ``jax.jit``. Nothing prunes the directory (each edit of
the package makes new entries, a few MB for the built-in default): delete it to reclaim the space.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import io
import logging
import os
import pickle
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np
from jax import export

log = logging.getLogger(__name__)

#: ``UAVJAX_PROGRAM_CACHE=0`` turns the stored traces off (every call is a plain ``jax.jit``).
ENV_OFF = "UAVJAX_PROGRAM_CACHE"
_SUBDIR = "uavjax-programs"
_PACKAGE_ROOT = Path(__file__).resolve().parents[1]


@functools.cache
def code_digest() -> str:
    """sha256 of this package's files (sources, built-in sweep, shipped weights) and the versions its
    traces depend on."""
    h = hashlib.sha256()
    files = (p for p in _PACKAGE_ROOT.rglob("*") if p.is_file() and "__pycache__" not in p.parts)
    for path in sorted(files):
        h.update(str(path.relative_to(_PACKAGE_ROOT)).encode())
        h.update(path.read_bytes())
    for dist in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "flax", "numpy"):
        try:
            h.update(f"{dist}={importlib.metadata.version(dist)}".encode())
        except importlib.metadata.PackageNotFoundError:
            h.update(f"{dist}=-".encode())
    return h.hexdigest()


def array_digest(tree) -> str:
    """sha256 of a pytree's structure and its array leaves' bytes (e.g. weights a program closes over)."""
    h = hashlib.sha256(str(jax.tree_util.tree_structure(tree)).encode())
    for leaf in jax.tree_util.tree_leaves(tree):
        a = np.asarray(leaf)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def cache_dir() -> Path | None:
    """Where programs are stored: beside the compilation cache, None when either is off."""
    base = jax.config.jax_compilation_cache_dir
    if not base or os.environ.get(ENV_OFF) == "0":
        return None
    return Path(base) / _SUBDIR


def _leaf_signature(x) -> str:
    aval = jax.typeof(x)
    return f"{aval.str_short(short_dtypes=True)}{'~w' if getattr(aval, 'weak_type', False) else ''}"


def _single_device(leaves) -> jax.Device | None:
    """The one device the call runs on: that of every ``jax.Array`` leaf (host values follow them;
    with none, the default device), or None when the leaves span several devices."""
    devices = set()
    for x in leaves:
        if isinstance(x, jax.Array):
            devices |= x.sharding.device_set
        elif not isinstance(x, (np.ndarray, np.generic, bool, int, float)):
            return None
    if not devices:
        return jax.local_devices()[0]
    return next(iter(devices)) if len(devices) == 1 else None


def lowering_platform(device) -> str:
    """The platform name ``jax.export`` lowers for on ``device``: a CUDA or ROCm device says ``"gpu"``
    (``Device.platform``), which export refuses at call time ("exported for 'gpu' but used on 'cuda'")."""
    if device.platform != "gpu":
        return device.platform
    default = export.default_export_platform()
    return default if default in ("cuda", "rocm") else "cuda"


def _tree_bytes(tree) -> bytes:
    """A pickle of a tree's structure and static data that depends on their values only.

    Pickle's memo writes a second reference to one object as a back-reference, but a copy equal to
    it in full: two equal trees whose static data share objects differently (e.g. a numpy dtype one
    process has interned and another has not) pickle to different bytes, and a later process would
    then miss the stored program and trace it again. Without the memo (``fast``: no self-referencing
    data here) equal trees give equal bytes.
    """
    buf = io.BytesIO()
    pickler = pickle.Pickler(buf, protocol=4)
    pickler.fast = True
    pickler.dump(tree)
    return buf.getvalue()


class Program:
    """``jax.jit(fn)`` whose per-signature trace is exported to disk and reused by later processes.

    ``key``: a string naming everything static that ``fn`` closes over (its config, weights digest,
    static ids). Two functions with the same ``key`` and name must trace to the same program.
    """

    def __init__(self, fn: Callable, key: str, name: str | None = None):
        self._jit = jax.jit(fn)
        self._fn = fn
        self._name = name or getattr(fn, "__name__", "program")
        self._key = key
        self._calls: dict[tuple, tuple[Callable, Any]] = {}
        self._failed = False

    @property
    def jitted(self):
        """The plain ``jax.jit(fn)`` (for ``.lower`` / ``.compile``: profiling, cost analysis)."""
        return self._jit

    @property
    def n_compiled(self) -> int:
        """Distinct input signatures called so far (one program each)."""
        return len(self._calls) + self._jit._cache_size()

    def __call__(self, *args):
        leaves, in_tree = jax.tree_util.tree_flatten(args)
        root = cache_dir()
        device = _single_device(leaves) if root is not None and not self._failed else None
        if device is None or jax.process_count() > 1:
            return self._jit(*args)
        # Host values and arrays on ``device`` make the same program: the signature names the device once.
        sig = (in_tree, (str(device), *(_leaf_signature(x) for x in leaves)))
        if sig not in self._calls:
            loaded = self._load_or_export(root, sig, in_tree, leaves, lowering_platform(device))
            if loaded is None:
                return self._jit(*args)
            self._calls[sig] = loaded
        call, out_tree = self._calls[sig]
        return jax.tree_util.tree_unflatten(out_tree, call(*leaves))

    def _digest(self, sig, in_tree, platform: str) -> str:
        h = hashlib.sha256()
        for part in (code_digest(), self._name, self._key, platform, "\n".join(sig[1])):
            h.update(part.encode())
            h.update(b"\0")
        h.update(_tree_bytes(in_tree))  # the tree's static data (e.g. an mjx.Model's options)
        for flag in ("jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_rank_promotion"):
            h.update(repr(getattr(jax.config, flag)).encode())
        h.update(os.environ.get("XLA_FLAGS", "").encode())
        return h.hexdigest()[:40]

    def _load_or_export(self, root: Path, sig, in_tree, leaves, platform: str):
        try:
            path = root / f"{self._name}-{self._digest(sig, in_tree, platform)}.exported"
        except (pickle.PicklingError, TypeError, AttributeError, RecursionError) as e:
            log.warning("program %s: inputs not fingerprintable (%s); traced as a plain jit", self._name, e)
            return None
        if path.exists():
            try:
                blob, out_tree = pickle.loads(path.read_bytes())
                return jax.jit(export.deserialize(blob).call), out_tree
            except Exception as e:  # a torn or foreign file: export again over it
                log.warning("program %s: stored trace %s unreadable (%s); exporting again", self._name, path, e)
        fn, out_trees = self._fn, []

        def flat(*flat_leaves):
            out = fn(*jax.tree_util.tree_unflatten(in_tree, flat_leaves))
            leaves_out, tree = jax.tree_util.tree_flatten(out)
            out_trees.append(tree)
            return leaves_out

        try:
            serialized = export.export(jax.jit(flat), platforms=[platform])(*leaves).serialize()
            blob = pickle.dumps((serialized, out_trees[-1]))
            # Call the program as a later process will load it (serialising drops the outputs' weak
            # types, which the next stage's signature holds).
            exported = export.deserialize(serialized)
        except Exception as e:  # e.g. a host callback, which an export cannot hold
            log.warning("program %s: not exportable (%s); traced as a plain jit", self._name, e)
            self._failed = True
            return None
        try:
            root.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=root, prefix=".tmp-")
            with os.fdopen(fd, "wb") as f:
                f.write(blob)
            os.chmod(tmp, 0o644)
            os.replace(tmp, path)  # atomic: a concurrent reader sees the whole file or none
        except OSError as e:  # a read-only or full cache: this process still runs the export
            log.warning("program %s: not stored (%s)", self._name, e)
        return jax.jit(exported.call), out_trees[-1]
