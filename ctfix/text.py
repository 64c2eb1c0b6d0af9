"""Names that must stay one line of text: structure, segment and fixture names.

A name travels into NRRD headers (one ``key:=value`` line each), label tables, JSON,
messages (``ctfix: error: ...`` is one line) and 3D Slicer. Any Unicode letter is fine
(``nerf_facial_é``, ``神経``); a line break or another control character would split a
header line or a message, and a lone surrogate (a file name that was not UTF-8) cannot
be written as UTF-8 at all.
"""

from __future__ import annotations

import unicodedata

# Control characters, line and paragraph separators (str.splitlines breaks on them), and
# surrogates (undecodable bytes of a file name).
_REFUSED_CATEGORIES = ("Cc", "Zl", "Zp", "Cs")
# Longer than this, a name is pasted text, and every message quoting it a wall.
MAX_NAME_CHARS = 200


def name_refusal(name: str) -> str | None:
    """Why ``name`` cannot be a name, or None.

    Parameters
    ----------
    name : str

    Returns
    -------
    str or None
        ``"is empty"``, ``"is longer than 200 characters"``, or which character is
        refused and where, e.g. ``"holds a control character (U+000A) at position 3"``.
    """
    if not name.strip():
        return "is empty"
    if len(name) > MAX_NAME_CHARS:
        return f"is longer than {MAX_NAME_CHARS} characters ({len(name)})"
    for position, char in enumerate(name):
        if unicodedata.category(char) in _REFUSED_CATEGORIES:
            what = "a byte that is not UTF-8" if unicodedata.category(char) == "Cs" else "a control character"
            label = unicodedata.name(char, "")
            code = f"U+{ord(char):04X}" + (f" {label}" if label else "")
            return f"holds {what} ({code}) at position {position}"
    return None


def quoted(name: str, limit: int = 60) -> str:
    """``repr(name)``, cut to ``limit`` characters with ``...`` (one short line, escapes visible)."""
    return repr(name) if len(name) <= limit else repr(name[:limit]) + "..."
