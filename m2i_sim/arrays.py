"""The one array checker every layer validates its inputs with: shape, dtype kind, finiteness.

A shape is a sequence of dims: an int is a fixed size, a str a named size (bound on first use in a
`dims` dict that several arrays share, so `("K", "M", "TP", 2)` and `("K",)` must agree on K), None
any size. Each layer raises its own error type (`ScenarioError` for scenes and metrics, `SpecError`
for plans and configs): the caller passes the class. Messages start with the field's name and say
what was expected; a non-finite value is reported with its index:

    Tracks.y_m: expected shape (3, 91), got (3, 90)
    xy_m: expected shape (A, T, 2) = (3, 91, 2), got (3, 90, 2)
    gt_valid: expected a bool array, got dtype float64
    gt_xy_m: non-finite value at index (1, 40, 0)
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from m2i_sim.errors import M2ISimError

Dim = int | str | None  # a fixed size, a named size (bound in `dims`) or any size

# How messages name the wanted array, by dtype kinds (sorted letters).
_KIND_WORDS = {"b": "a bool array", "f": "a float array", "iu": "an integer array", "i": "an integer array",
               "fiu": "a numeric array"}


def _shape_text(shape: Sequence[Dim]) -> str:
    """A shape as numpy prints it, with names for named sizes and * for any: (K, M, TP, 2), (*, 2), (3,)."""
    inner = ", ".join("*" if size is None else str(size) for size in shape)
    return f"({inner},)" if len(shape) == 1 else f"({inner})"


def _wanted(kinds: str | None, dtype: npt.DTypeLike | None) -> str:
    """'a bool array', 'a float array', ...: the array a dtype message asks for."""
    letters = np.dtype(dtype).kind if dtype is not None else "".join(sorted(kinds or ""))
    return _KIND_WORDS.get(letters, f"an array of dtype kind in {letters!r}")


def check_finite(name: str, arr: np.ndarray, *, error: type[M2ISimError], where: np.ndarray | None = None) -> None:
    """Raise `error` naming the first non-finite entry of `arr`; only entries where `where` is True count
    (`where` covers the leading axes of `arr` and broadcasts over the rest)."""
    bad = ~np.isfinite(arr)
    if where is not None:
        bad &= where.reshape(where.shape + (1,) * (arr.ndim - where.ndim))
    if bad.any():
        raise error(f"{name}: non-finite value at index {tuple(np.argwhere(bad)[0].tolist())}")


def _check_shape(name: str, arr: np.ndarray, shape: Sequence[Dim], dims: dict[str, int],
                 error: type[M2ISimError]) -> None:
    """Raise unless `arr` has `shape`; named sizes not yet in `dims` are bound to `arr`'s."""
    matches = arr.ndim == len(shape)
    if matches:
        for size, actual in zip(shape, arr.shape):
            if size is None:
                continue
            expected = dims.setdefault(size, actual) if isinstance(size, str) else size
            if expected != actual:
                matches = False
                break
    if not matches:
        want = _shape_text(shape)
        bound = _shape_text([dims.get(size, size) if isinstance(size, str) else size for size in shape])
        raise error(f"{name}: expected shape {want}{'' if bound == want else ' = ' + bound}, got {arr.shape}")


def check_array(name: str, value: object, shape: Sequence[Dim], *, error: type[M2ISimError],
                kinds: str | None = None, dtype: npt.DTypeLike | None = None, dims: dict[str, int] | None = None,
                finite: bool | np.ndarray = True, require_ndarray: bool = False,
                expected_dtype: str | None = None, exact_dtype: bool = False) -> np.ndarray:
    """`value` as a checked numpy array; raises `error` with a message that starts with `name`.

    Args:
        name: the field, as messages name it ("Tracks.x_m", "pred_xy_m", "lane_centres_m[1]").
        shape: the wanted shape (see the module docstring); `dims` binds its named sizes, shared
            between calls (a fresh dict when None).
        kinds: the dtype kinds the given values may have ("f", "fiu", "iu", "b"); None: any that
            numpy converts to `dtype` (a failed conversion raises `error` too).
        dtype: the dtype of the result; None keeps the given one. With `kinds` the checked values
            are converted after the checks, into a new array (`astype`); without, `np.asarray`
            converts them first (no copy when they already have that dtype).
        finite: True: every entry must be finite; False: no check; a bool array: only the entries
            where it is True (it covers the leading axes). Only float results are checked.
        require_ndarray: the value must already be a numpy array (it is returned as it is, never
            copied, when no conversion is asked for).
        expected_dtype: how the dtype message names the wanted array; default from `kinds` or
            `dtype` ("a bool array", "a float array", "a numeric array", ...; "a float32 array" with
            `exact_dtype`).
        exact_dtype: (with `dtype`) the values must already have exactly `dtype` (a float64 array
            is no float32 one); nothing is converted (`kinds` is not read).
    """
    if require_ndarray and not isinstance(value, np.ndarray):
        raise error(f"{name}: expected a numpy array, got {type(value).__name__}")
    if exact_dtype:
        arr = np.asarray(value)
        if arr.dtype != np.dtype(dtype):
            raise error(f"{name}: expected {expected_dtype or f'a {np.dtype(dtype)} array'}, got dtype {arr.dtype}")
    elif kinds is None and dtype is not None:
        try:
            arr = np.asarray(value, dtype=dtype)
        except (TypeError, ValueError) as exc:
            raise error(f"{name}: expected {expected_dtype or _wanted(kinds, dtype)} ({exc})") from exc
    else:
        arr = np.asarray(value)
        if kinds is not None and arr.dtype.kind not in kinds:
            raise error(f"{name}: expected {expected_dtype or _wanted(kinds, dtype)}, got dtype {arr.dtype}")
    _check_shape(name, arr, shape, {} if dims is None else dims, error)
    if dtype is not None and kinds is not None and not exact_dtype:
        arr = arr.astype(dtype)
    if arr.dtype.kind in "fc" and finite is not False:
        check_finite(name, arr, error=error, where=finite if isinstance(finite, np.ndarray) else None)
    return arr
