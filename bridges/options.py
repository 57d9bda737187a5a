"""The option-dataclass helpers bridges use, re-exported from :mod:`fedrl.options`.

Every bridge's options are a frozen keyword-only dataclass built with :func:`build_options` and
checked with :func:`check_field_types` and :func:`require` (the idiom of every configuration
section of fedrl; see :mod:`fedrl.options`).
"""

from fedrl.options import (
    build_options,
    check_field_types,
    require,
    require_choice,
    require_positive,
)

__all__ = ["build_options", "check_field_types", "require", "require_choice", "require_positive"]
