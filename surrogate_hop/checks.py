"""Checks of the values a user can pass in, one helper per kind of value.

Every public entry (the command line and the Python API) converts its
arguments with these helpers before any work, so that a bad value gives one
:class:`SurrogateHopError` whose message names the argument, shows the value
and says what is allowed, instead of a traceback from deep inside numpy,
numba or HDF5, or a silent conversion (a complex number losing its imaginary
part, the string "1.5" read as a number, a bool read as 0 or 1).

>>> from surrogate_hop import checks
>>> checks.real_number(1e-12, "rtol", 1e-14, 1e-4)
1e-12
>>> checks.real_number("1", "rtol")          # doctest: +SKIP
SurrogateHopError: rtol must be a number, got '1' (str)
"""
import math
import numbers

import numpy as np

from .errors import SurrogateHopError

__all__ = ["SEED_MAX", "shown", "real_number", "whole_number", "seed", "real_array",
           "flag", "choice"]

SEED_MAX = 2 ** 63 - 1     # seeds are stored as int64 (HDF5 attributes, numpy)
SHOWN_CHARS = 60           # a value longer than this is cut in messages (a 400-digit
                           # number should not fill the terminal)


def shown(v, limit=SHOWN_CHARS):
    """``repr(v)`` cut to ``limit`` characters, for messages."""
    try:
        text = repr(v)
    except Exception:       # a value whose repr fails still gets a message
        text = f"<{type(v).__name__}>"
    if len(text) > limit:
        text = text[:limit - 15] + f"...({len(text)} chars)"
    return text


def _num(v):
    """A range end as text: whole numbers exactly, floats in %g."""
    return str(v) if isinstance(v, (int, np.integer)) else f"{v:g}"


def _range_text(lo, hi, lo_open=False, hi_open=False):
    if lo is not None and hi is not None:
        return f"in {'(' if lo_open else '['}{_num(lo)}, {_num(hi)}{')' if hi_open else ']'}"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {_num(lo)}"
    if hi is not None:
        return f"{'<' if hi_open else '<='} {_num(hi)}"
    return ""


def _is_bool(v):
    return isinstance(v, (bool, np.bool_))


def real_number(v, name, lo=None, hi=None, *, lo_open=False, hi_open=False, hint=""):
    """A finite real number in a range, as a float.

    Parameters
    ----------
    v : object
        int, float or a numpy real scalar (not bool, complex or str).
    name : str
        What the value is, as the message shows it (e.g. ``"--rtol"``).
    lo, hi : float, optional
        Allowed range; ``lo_open``/``hi_open`` exclude the ends.
    hint : str
        Appended to the message (e.g. what the value means).

    Returns
    -------
    float

    Raises
    ------
    SurrogateHopError
        Not a real number, not finite, too large for a float, or out of range.
    """
    def fail(why=""):
        # the message is built only on failure: this check sits on hot paths
        rng = _range_text(lo, hi, lo_open, hi_open)
        tail = f"; {hint}" if hint else ""
        number = "a number " + rng if rng else "a number"
        if why == "type":
            text = f"must be {number}, got {shown(v)} ({type(v).__name__})"
        elif why == "overflow":
            text = f"must be {number}, got {shown(v)} (too large for a float)"
        elif why == "finite":
            text = f"must be a finite number{' ' + rng if rng else ''}, got {shown(v)}"
        else:
            text = f"must be {rng}, got {shown(v)}"
        return SurrogateHopError(f"{name} {text}{tail}")

    if type(v) is float:        # the common case, without the ABC check
        x = v
    elif _is_bool(v) or not isinstance(v, numbers.Real):
        raise fail("type")
    else:
        try:
            x = float(v)
        except (OverflowError, ValueError, TypeError):
            raise fail("overflow") from None
    if not math.isfinite(x):
        raise fail("finite")
    if ((lo is not None and (x < lo or (lo_open and x == lo)))
            or (hi is not None and (x > hi or (hi_open and x == hi)))):
        raise fail()
    return x


def whole_number(v, name, lo=None, hi=None, *, hint=""):
    """A whole number (int or numpy integer, not bool) in [lo, hi], as an int."""
    def fail(with_type):
        rng = _range_text(lo, hi)
        number = "a whole number " + rng if rng else "a whole number"
        kind = f" ({type(v).__name__})" if with_type else ""
        return SurrogateHopError(f"{name} must be {number}, got {shown(v)}{kind}"
                                 + (f"; {hint}" if hint else ""))

    if _is_bool(v) or not isinstance(v, numbers.Integral):
        raise fail(True)
    v = int(v)
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise fail(False)
    return v


def seed(v, name="seed"):
    """A seed: a whole number in [0, SEED_MAX]."""
    return whole_number(v, name, 0, SEED_MAX)


def flag(v, name):
    """A bool (True/False or a numpy bool), as a bool."""
    if not _is_bool(v):
        raise SurrogateHopError(f"{name} must be True or False, got {shown(v)} "
                                f"({type(v).__name__})")
    return bool(v)


def choice(v, name, allowed):
    """One of ``allowed`` (compared with ==, so a str must be a str)."""
    if not isinstance(v, str) or v not in allowed:
        raise SurrogateHopError(f"unknown {name} {shown(v)}; use one of "
                                f"{', '.join(map(str, allowed))}")
    return v


_KIND_NAMES = {"b": "booleans", "c": "complex numbers", "U": "strings", "S": "byte strings",
               "O": "Python objects", "M": "dates", "m": "time spans", "V": "records"}


def real_array(a, name, *, shape=None, finite=False, hint=""):
    """An array of real numbers as C-contiguous float64.

    Integers and floats of any width are converted; booleans, complex
    numbers, strings (even numeric ones), objects that are not all real
    numbers, and ragged nesting are refused.

    Parameters
    ----------
    a : array_like
    name : str
        What the array is, for the message.
    shape : tuple, optional
        Required shape; None entries match any length.
    finite : bool
        Also refuse NaN and infinite entries (the message names the first).

    Returns
    -------
    ndarray of float64
    """
    if type(a) is float:
        a = np.asarray(a)       # a Python float: a 0-d float64 array
    if type(a) is np.ndarray and a.dtype == np.float64 and a.flags.c_contiguous:
        arr = a                 # the common case: nothing to convert
        if shape is not None or finite:
            return _checked(arr, arr, name, shape, finite, hint)
        return arr
    tail = f"; {hint}" if hint else ""
    if a is None or isinstance(a, (str, bytes, dict, set)):
        raise SurrogateHopError(f"{name} must be an array of numbers, got {shown(a)} "
                                f"({type(a).__name__}){tail}")
    try:
        arr = np.asarray(a)
    except (ValueError, TypeError):
        raise SurrogateHopError(f"{name} must be a rectangular array of numbers (rows of "
                                f"equal length), got {shown(a)}{tail}") from None
    kind = arr.dtype.kind
    if kind == "O":
        # e.g. a list mixing numbers and None, or Python ints beyond int64
        flat = arr.ravel()
        for v in flat:
            if _is_bool(v) or not isinstance(v, numbers.Real):
                raise SurrogateHopError(f"{name} must hold real numbers only, got the entry "
                                        f"{shown(v)} ({type(v).__name__}){tail}")
        try:
            arr = np.array([float(v) for v in flat], dtype=np.float64).reshape(arr.shape)
        except (OverflowError, ValueError):
            raise SurrogateHopError(f"{name} holds a number too large for a float{tail}") from None
    elif kind not in "iuf":
        what = _KIND_NAMES.get(kind, f"dtype {arr.dtype}")
        raise SurrogateHopError(f"{name} must hold real numbers, got an array of {what} "
                                f"(dtype {arr.dtype}){tail}")
    with np.errstate(over="ignore"):     # float128 beyond float64: inf, refused below
        out = np.asarray(arr, dtype=np.float64, order="C")   # keeps a 0-d array 0-d
    return _checked(arr, out, name, shape, finite, hint)


def _checked(arr, out, name, shape, finite, hint):
    """real_array's shape and finiteness checks of ``out`` (converted from ``arr``)."""
    tail = f"; {hint}" if hint else ""
    if shape is not None:
        if out.ndim != len(shape) or any(s is not None and s != d
                                         for s, d in zip(shape, out.shape)):
            want = "(" + ", ".join("n" if s is None else str(s) for s in shape) + \
                   ("," if len(shape) == 1 else "") + ")"
            raise SurrogateHopError(f"{name} must have shape {want}, got shape "
                                    f"{out.shape}{tail}")
    if finite:
        bad = ~np.isfinite(out)
        if bad.any():
            idx = np.unravel_index(int(np.argmax(bad)), out.shape)
            where = f" at index {tuple(int(i) for i in idx)}" if out.ndim else ""
            raise SurrogateHopError(f"{name} must hold finite numbers, got "
                                    f"{arr[idx] if out.ndim else arr!r}{where}{tail}")
    return out
