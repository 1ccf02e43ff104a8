"""Checks of constructor arguments: each bad value raises an error naming the argument."""

from __future__ import annotations

import difflib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from drift_envs.errors import InvalidArgumentError, UnknownKeywordError


def check_positive_int(name: str, value: Any) -> int:
    """``value`` as an int, or :class:`InvalidArgumentError` unless it is an integer >= 1."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise InvalidArgumentError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def check_choice(name: str, value: Any, choices: Sequence[str]) -> str:
    """``value``, or :class:`InvalidArgumentError` listing ``choices`` when it is not one."""
    if value not in choices:
        raise InvalidArgumentError(f"{name} must be one of {tuple(choices)}, got {value!r}")
    return value


def check_keywords(owner: str, kwargs: Mapping[str, Any], valid: Sequence[str]) -> dict[str, Any]:
    """``kwargs`` as a dict, or :class:`UnknownKeywordError` naming the keywords ``owner``
    does not take (with the closest valid one, if any is close) and listing the valid ones."""
    unknown = [name for name in kwargs if name not in valid]
    if unknown:
        hints = []
        for name in unknown:
            close = _closest(name, valid)
            hints.append(f"{name!r} (did you mean {close!r}?)" if close else repr(name))
        raise UnknownKeywordError(
            f"{owner} got unknown keyword argument(s) {', '.join(hints)}; "
            f"the valid keywords are ({', '.join(valid)})"
        )
    return dict(kwargs)


def _closest(name: str, valid: Sequence[str]) -> str | None:
    """The valid keyword ``name`` most likely meant: a close spelling, else the only one it
    abbreviates (``obs`` for ``obs_type``)."""
    close = difflib.get_close_matches(name, valid, n=1)
    if close:
        return close[0]
    longer = [v for v in valid if v.startswith(name)] if len(name) >= 3 else []
    return longer[0] if len(longer) == 1 else None
