"""Shared terminal output of the command line: consoles, tables that wrap, progress bars."""

from __future__ import annotations

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

console = Console()
if not console.is_terminal:
    console.width = 160  # piped or captured output: wide enough that table cells stay whole
err_console = Console(stderr=True)


def table(title: str, *columns: str) -> Table:
    """A table whose cells wrap rather than truncate (output is often piped or read in narrow terminals)."""
    out = Table(title=title)
    for col in columns:
        out.add_column(col, overflow="fold")
    return out


def progress() -> Progress:
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=err_console,
        transient=True,
    )
