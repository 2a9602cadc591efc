"""The one error family of bev2pr: every error it raises for bad input is a :class:`Bev2prError`.

Each room keeps its own subclass (``DatasetError``, ``CheckpointError``, ``PlaceDatabaseError``, …), raised where
the fault is and never re-wrapped, so ``except Bev2prError`` catches any of them and the message still says what
is wrong and what would be right. It subclasses ``ValueError`` so code written against ``ValueError`` keeps
working. The commands catch it and print one line.
"""
from __future__ import annotations


class Bev2prError(ValueError):
    """Bad input to bev2pr: a path, a field, a file or an option that is not what it needs; the message names it
    and says what would do."""

    def within(self, where: str) -> Bev2prError:
        """This error with ``where`` (what it was met in: a run, a config key) leading its message, for
        ``raise err.within(...)``: its class and traceback stay, so nothing is re-wrapped."""
        self.args = (f"{where}: {self.args[0]}" if self.args else where, *self.args[1:])
        return self


def first_line(err: BaseException) -> str:
    """``Type: first line of the message`` (at most 300 characters) of a foreign error, for a one-line message that
    says what went wrong underneath."""
    text = str(err).strip()
    return f"{type(err).__name__}: {text.splitlines()[0][:300]}" if text else type(err).__name__


__all__ = ["Bev2prError", "first_line"]
