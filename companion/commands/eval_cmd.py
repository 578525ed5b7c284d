"""``companion eval ...``: the parent parser that evaluation sub-commands hang off.

Each evaluation module (``eval_detector``, ``eval_localization``, ...) registers its own sub-command::

    from companion.commands.eval_cmd import get_eval_subparsers

    def register(sub):
        esub = get_eval_subparsers(sub)
        p = esub.add_parser("detector", help=...)
        p.set_defaults(func=...)

The first caller creates the ``eval`` parser; later callers get the same sub-parsers object back (cached per
top-level sub-parsers object, so building the parser twice in one process works).
"""

from __future__ import annotations

from typing import Any

__all__ = ["eval_subparsers", "get_eval_subparsers", "register"]

_CACHE: dict[int, tuple[Any, Any]] = {}


def get_eval_subparsers(sub: Any) -> Any:
    """The ``eval`` parser's sub-parsers object for the top-level ``sub``, created on first use."""
    hit = _CACHE.get(id(sub))
    if hit is not None and hit[0] is sub:
        return hit[1]
    p = sub.add_parser("eval", help="evaluate the detector or the localization on labelled data")
    esub = p.add_subparsers(dest="eval_command", metavar="WHAT", required=True)
    _CACHE[id(sub)] = (sub, esub)
    return esub


# The name the brief used as well.
eval_subparsers = get_eval_subparsers


def register(sub: Any) -> None:
    """Create the ``eval`` parser (idempotent); the sub-commands come from their own modules."""
    get_eval_subparsers(sub)
