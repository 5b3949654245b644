"""Terminal output that never breaks a number or a name, in a terminal, a pipe or a CI log.

rich lays tables out to the console's width and folds cells that do not fit, which splits
``0.0040034`` into ``0.0040034`` / ``9`` and ``magnetometer`` into ``magnetomet`` / ``er``. So:
when the stream is not a terminal (piped, redirected, CI) the console is made wide and every
table is printed at its natural width, one row per line; in a terminal too narrow for a table
its rows are printed as records, one ``column: value`` per line, instead of folding.

Names and text from logs (topics, file names, error messages) can hold control characters; an
escape sequence in a topic name must not drive the user's terminal. :class:`SafeConsole` shows
every control character and undecodable byte as a visible escape (``\\x1b``), in text and in
table cells alike, while rich's own styling still reaches a terminal.
"""

from __future__ import annotations

import io
import sys
import unicodedata
from typing import IO, Any

from rich.cells import cell_len
from rich.console import Console, RenderableType
from rich.table import Table
from rich.text import Text

#: Width of a console that is not a terminal: wide enough that rich folds nothing.
WIDE = 10_000


def printable(text: str) -> str:
    """Return text with control characters (but newline and tab) and surrogates escaped."""
    if text.isprintable():
        return text
    return "".join(ch if ch in "\n\t" or unicodedata.category(ch) not in ("Cc", "Cs")
                   else ch.encode("unicode_escape", "backslashreplace").decode("ascii")
                   for ch in text)


def _safe(obj: Any) -> Any:
    """Return a renderable with its user-supplied text made printable (str, Text, Table)."""
    if isinstance(obj, str):
        return printable(obj)
    if isinstance(obj, Text):
        clean = printable(obj.plain)
        return obj if clean == obj.plain else Text(clean, style=obj.style)
    if isinstance(obj, Table):
        for attr in ("title", "caption"):
            value = getattr(obj, attr)
            if value is not None:
                setattr(obj, attr, _safe(value))
        for column in obj.columns:
            column._cells = [_safe(c) for c in column._cells]  # rich keeps cells there
    return obj


class SafeConsole(Console):
    """A rich Console whose ``print`` escapes control characters in what it is given."""

    def print(self, *objects: Any, **kwargs: Any) -> None:
        """Print like rich, after :func:`printable` on every text and table cell."""
        super().print(*(_safe(o) for o in objects), **kwargs)


def make_console(stderr: bool = False) -> Console:
    """Return a console for stdout (or stderr): terminal width in a terminal, else wide."""
    stream: IO[str] = sys.stderr if stderr else sys.stdout
    tty = stream.isatty()
    return SafeConsole(stderr=stderr, highlight=False, width=None if tty else WIDE,
                       soft_wrap=not tty)


def _plain(cell: RenderableType) -> str:
    """Return a table cell's text without markup."""
    if isinstance(cell, Text):
        return cell.plain
    return Text.from_markup(str(cell)).plain


def records(table: Table) -> list[str]:
    """Return a table as lines of records: a title line, then ``column: value`` per cell."""
    lines: list[str] = []
    if table.title:
        lines.append(_plain(table.title))
    headers = [_plain(c.header) for c in table.columns]
    columns = [[_plain(cell) for cell in c.cells] for c in table.columns]
    for row in range(table.row_count):
        cells = [(h, col[row]) for h, col in zip(headers, columns, strict=True)
                 if row < len(col) and col[row].strip()]
        if not cells:
            continue
        first = f"{cells[0][0]}: {cells[0][1]}" if cells[0][0] else cells[0][1]
        lines.append(f"- {first}".replace("\n", " "))
        for head, value in cells[1:]:
            lines.append(f"    {head or '-'}: {' '.join(value.split())}")
    if table.caption:
        lines.extend(_plain(table.caption).splitlines())
    return lines


def natural_width(table: Table) -> int:
    """Return the width of the widest line of a table laid out with no width limit."""
    wide = Console(file=io.StringIO(), width=WIDE, color_system=None, highlight=False)
    with wide.capture() as captured:
        wide.print(table)
    return max((cell_len(line.rstrip()) for line in captured.get().splitlines()), default=0)


def print_table(console: Console, table: Table) -> None:
    """Print a table whole: as it is where it fits, else as records (see the module doc)."""
    if console.width >= WIDE or natural_width(table) <= console.width:
        console.print(table)
        return
    for line in records(table):  # rich wraps a long record at spaces, never inside a word
        console.print(line, markup=False, highlight=False, overflow="fold")
