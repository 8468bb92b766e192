"""A restricted unpickler for the pickle files of the VoxelPose releases.

The Shelf/Campus releases ship 2D detections (``pred_*_maskrcnn_hrnet_coco.pkl``)
and the synthetic pose bank (``panoptic_training_pose.pkl``) as Python pickles.
A plain ``pickle.load`` runs whatever callable the file names, so a file from
an untrusted download can execute code. ``load_pickle`` resolves globals only
from a fixed allow-list: plain containers and the numpy array/scalar/dtype
reconstruction functions, under both the numpy 1.x (``numpy.core``) and the
numpy 2.x (``numpy._core``) module names. Anything else raises
``UnsafePickleError`` naming the file and the refused global, before it is
called.
"""

import collections
import os
import pickle
import struct

import numpy as np


class UnsafePickleError(pickle.UnpicklingError):
    """A pickle names a global outside the allow-list (it is never called)."""


class PickleReadError(ValueError):
    """A pickle file is truncated, corrupt or otherwise unreadable."""


def _numpy_core():
    """numpy's core package: ``numpy._core`` on numpy 2, ``numpy.core`` on 1.x."""
    # Going through numpy._core avoids numpy 2's DeprecationWarning for numpy.core
    # while still reading files written by numpy 1.x.
    try:
        from numpy import _core as core  # numpy >= 2
    except ImportError:  # pragma: no cover - numpy 1.x
        from numpy import core
    return core


def _multiarray(name):
    return lambda: getattr(_numpy_core().multiarray, name)


def _numeric(name):
    return lambda: getattr(_numpy_core().numeric, name)


_BUILTINS = ("list", "dict", "tuple", "set", "frozenset", "int", "float", "complex",
             "bool", "str", "bytes", "bytearray", "slice", "range")

# (module, name) -> zero-argument resolver. Every entry is a constructor of
# plain data; none runs code named by the file.
_ALLOWED = {
    **{("builtins", n): (lambda n=n: getattr(__import__("builtins"), n)) for n in _BUILTINS},
    ("collections", "defaultdict"): lambda: collections.defaultdict,
    ("collections", "OrderedDict"): lambda: collections.OrderedDict,
    # Python 2 / protocol-2 pickles wrap bytes as _codecs.encode(str, "latin1").
    ("_codecs", "encode"): lambda: __import__("codecs").encode,
    ("numpy", "ndarray"): lambda: np.ndarray,
    ("numpy", "dtype"): lambda: np.dtype,
}
for _core_name in ("numpy.core", "numpy._core"):
    _ALLOWED[(f"{_core_name}.multiarray", "_reconstruct")] = _multiarray("_reconstruct")
    _ALLOWED[(f"{_core_name}.multiarray", "scalar")] = _multiarray("scalar")
    _ALLOWED[(f"{_core_name}.numeric", "_frombuffer")] = _numeric("_frombuffer")

# Python 2 module names, as the default find_class would map them.
_MODULE_ALIASES = {"__builtin__": "builtins", "copy_reg": "copyreg"}

ALLOWED_GLOBALS = tuple(sorted(f"{m}.{n}" for m, n in _ALLOWED))


class _RestrictedUnpickler(pickle.Unpickler):
    """An Unpickler whose ``find_class`` only resolves ``_ALLOWED`` globals."""

    def __init__(self, file, path):
        # latin1 is what numpy documents for Python 2 pickles holding arrays.
        super().__init__(file, encoding="latin1")
        self._path = path

    def find_class(self, module, name):
        resolver = _ALLOWED.get((_MODULE_ALIASES.get(module, module), name))
        if resolver is None:
            raise UnsafePickleError(
                f"{self._path}: refused to load global '{module}.{name}': only plain "
                f"containers and numpy arrays are allowed ({', '.join(ALLOWED_GLOBALS)})")
        return resolver()


def load_pickle(path: str | os.PathLike):
    """Loads a pickle, allowing only containers and numpy arrays/scalars/dtypes.

    Args:
      path: the ``.pkl`` file.

    Returns:
      The unpickled object (dicts, lists, numbers, strings, numpy arrays...).

    Raises:
      UnsafePickleError: the file names any other global (e.g. ``os.system``);
        it is refused before being called. The message names the file and global.
      PickleReadError: the file is truncated or corrupt (message names the file).
      FileNotFoundError: the file does not exist.
    """
    path = os.fspath(path)
    with open(path, "rb") as f:
        try:
            return _RestrictedUnpickler(f, path).load()
        except UnsafePickleError:
            raise
        except (EOFError, pickle.UnpicklingError, ValueError, TypeError, AttributeError,
                IndexError, KeyError, struct.error, UnicodeDecodeError, OverflowError) as exc:
            size = os.path.getsize(path)
            raise PickleReadError(
                f"{path}: cannot read pickle ({size} bytes; truncated or corrupt?): "
                f"{type(exc).__name__}: {exc}") from exc
