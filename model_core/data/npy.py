""".npy arrays from untrusted bytes: the header is read and checked before numpy allocates anything.

``np.load`` (which this replaces for bytes in memory) trusts the header: a 128-byte file declaring shape
(10**12, 3) makes it allocate 11 TiB up front (MemoryError), and a damaged header surfaces as OverflowError,
SyntaxError or tokenize's TokenError, not only ValueError. ``read_npy`` turns every unreadable file into a
ValueError naming it, and reads only once the data the header declares is there; ``declared_shape`` gives the
shape from the header alone, so a caller can refuse a file that is too large before reading it (as
``ply.declared_vertices`` does); ``npy_bytes`` writes one.
"""

from __future__ import annotations

import io
import math
import tokenize
import warnings

import numpy as np

# numpy's header parser warns when it has to repair a header (as for files written by Python 2); the header is
# checked below whatever it was
warnings.filterwarnings("ignore", message=r"Reading `\.npy` or `\.npz` file required additional header parsing",
                        category=UserWarning)

# What numpy's header parser raises for a damaged header besides ValueError (a bad literal, an unterminated
# dict, an integer too large for a C long, a descr that is no dtype)
_HEADER_ERRORS = (ValueError, TypeError, OverflowError, SyntaxError, tokenize.TokenError, EOFError)


def _header(data: bytes) -> tuple[tuple[int, ...], bool, np.dtype, int]:
    """(shape, fortran_order, dtype, offset of the array data) from the header; raises the parser's errors."""
    f = io.BytesIO(data)
    version = np.lib.format.read_magic(f)
    if version == (1, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
    elif version in ((2, 0), (3, 0)):
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
    else:
        raise ValueError(f"unsupported .npy format version {version}")
    if dtype.subdtype is not None:  # such as ('<f4', (3,)); np.load itself cannot read these back
        raise ValueError(f"a sub-array dtype {dtype}; expected a plain dtype, the axes in the shape")
    # numpy's parser takes any Python int (and bools, which are ints) as a dimension; numpy can hold only
    # non-negative dimensions whose product (zeros aside) fits its index type
    if any(isinstance(n, bool) or not isinstance(n, int) for n in shape):
        raise ValueError(f"shape {shape}: expected whole-number dimensions")
    if any(n < 0 for n in shape):
        raise ValueError(f"negative dimension in shape {shape}")
    if math.prod(n for n in shape if n) > np.iinfo(np.intp).max:
        raise ValueError(f"shape {shape} is larger than numpy can index")
    return shape, fortran, dtype, f.tell()


def declared_shape(data: bytes) -> tuple[int, ...] | None:
    """The shape a .npy header declares, from the header alone; None without a readable one."""
    try:
        return _header(data)[0]
    except _HEADER_ERRORS:
        return None


def npy_bytes(array: np.ndarray, version: tuple[int, int] | None = None) -> bytes:
    """The bytes of a .npy file holding ``array`` (no pickles); ``version`` picks the format (1, 0), (2, 0) or
    (3, 0), default the oldest that can hold it."""
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.asanyarray(array), version=version, allow_pickle=False)
    return buf.getvalue()


def read_npy(data: bytes, label: str = "npy") -> np.ndarray:
    """The array of a .npy file (no pickles). Raises ValueError naming ``label`` for a file that is not a readable
    .npy array, whose dtype holds Python objects, or whose data is shorter than its header says (bytes after the
    array are ignored, as np.load ignores them)."""
    try:
        shape, fortran, dtype, offset = _header(data)
    except _HEADER_ERRORS as err:
        raise ValueError(f"{label}: not a readable .npy array ({type(err).__name__}: {err})") from err
    if dtype.hasobject:
        raise ValueError(f"{label}: a .npy array of Python objects (dtype {dtype}) is not read (no pickles)")
    expected = math.prod(shape) * dtype.itemsize
    if expected > len(data) - offset:
        raise ValueError(f"{label}: the .npy header declares shape {shape} of {dtype} ({expected} bytes of data), "
                         f"the file holds {len(data) - offset}")
    try:
        flat = np.frombuffer(data, dtype=dtype, count=math.prod(shape), offset=offset).copy()  # writable, owned
        return flat.reshape(shape, order="F" if fortran else "C")
    except ValueError as err:  # e.g. a dtype of zero bytes
        raise ValueError(f"{label}: not a readable .npy array ({err})") from err
