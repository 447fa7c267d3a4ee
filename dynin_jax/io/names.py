"""Name suggestions for errors about unknown names: `unknown source 'fractl'; did you mean 'fractal'?`."""

from __future__ import annotations

import difflib

CUTOFF = 0.5  # the config errors' similarity threshold (difflib's own default is 0.6)


def closest_name(name, options, cutoff: float = CUTOFF) -> str | None:
    """The option most like `name` (difflib ratio >= `cutoff`), or None. Names and options compare as str."""
    close = difflib.get_close_matches(str(name), [str(o) for o in options], n=1, cutoff=cutoff)
    return close[0] if close else None


def did_you_mean(name, options, cutoff: float = CUTOFF) -> str:
    """"; did you mean 'x'?" for the closest of `options`, or "" (appended to "unknown ..." messages)."""
    close = closest_name(name, options, cutoff)
    return f"; did you mean {close!r}?" if close is not None else ""
