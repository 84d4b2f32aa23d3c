"""What the recipes share as command-line programs."""

from __future__ import annotations

import sys
import warnings
from typing import TextIO


def one_line_warnings() -> None:
    """Show warnings as one ``warning:`` line each on stderr, like the recipes' other messages
    (Python's default adds the warning's source file and line, which a user of the command
    cannot act on). Categories other than ``UserWarning`` are named in the line."""

    def show(
        message: Warning | str,
        category: type[Warning],
        filename: str,
        lineno: int,
        file: TextIO | None = None,
        line: str | None = None,
    ) -> None:
        kind = "" if category is UserWarning else f" ({category.__name__})"
        print(f"warning{kind}: {message}", file=sys.stderr if file is None else file)

    warnings.showwarning = show
