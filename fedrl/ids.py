"""Client and update ids: the one rule both sides apply (the server refuses any other id)."""

from __future__ import annotations

import re

ID_RULE = "1-128 characters of letters, digits and _.:@- starting with a letter or digit"
"""The rule in words, for error messages."""
_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.:@-]{0,127}")


def is_valid_id(value: object) -> bool:
    """Whether ``value`` is a string the server accepts as a client or update id."""
    return isinstance(value, str) and _ID.fullmatch(value) is not None
