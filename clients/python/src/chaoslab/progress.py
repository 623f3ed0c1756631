"""Progress bars for ``Job.wait``: a line on a terminal, a bar in Jupyter.

A terminal gets the same one-line bar as ``chaoslab submit --wait``,
redrawn with a carriage return on stderr. A Jupyter kernel gets an HTML
``<progress>`` element in the cell's output, updated in place through
IPython's display handle, so no widget extension is needed. Anything else
(a script's log, CI) gets nothing. A report behind the last one drawn is
dropped unless the total changed (a replayed stream, a restarted job).
"""

from __future__ import annotations

import sys
import time
from typing import Any, Callable, Protocol

WIDTH = 30


class Bar(Protocol):
    def draw(self, done: int, total: int) -> None: ...

    def finish(self) -> None: ...


class _Base:
    def __init__(self) -> None:
        self.started = time.monotonic()
        self.last: tuple[int, int] | None = None

    def _accept(self, done: int, total: int) -> bool:
        if self.last is not None and self.last[1] == total and done < self.last[0]:
            return False
        self.last = (done, total)
        return True


def line(done: int, total: int, seconds: float) -> str:
    fraction = 1.0 if total == 0 else min(max(done / total, 0.0), 1.0)
    filled = min(round(fraction * WIDTH), WIDTH)
    return (
        f"\r[{'#' * filled}{'.' * (WIDTH - filled)}] {100 * fraction:5.1f}% "
        f"({done}/{total}) {seconds:6.1f} s"
    )


class TerminalBar(_Base):
    def draw(self, done: int, total: int) -> None:
        if self._accept(done, total):
            sys.stderr.write(line(done, total, time.monotonic() - self.started))
            sys.stderr.flush()

    def finish(self) -> None:
        if self.last is not None:
            sys.stderr.write("\n")
            sys.stderr.flush()


class NotebookBar(_Base):
    def __init__(self, display: Any, html: Any) -> None:
        super().__init__()
        self._html = html
        self._handle = display(html(self._render(0, 0)), display_id=True)

    @staticmethod
    def _render(done: int, total: int) -> str:
        return (
            f'<progress value="{done}" max="{max(total, 1)}" style="width:30em"></progress>'
            f" {done}/{total}"
        )

    def draw(self, done: int, total: int) -> None:
        if self._accept(done, total) and self._handle is not None:
            self._handle.update(self._html(self._render(done, total)))

    def finish(self) -> None:
        pass


class CallbackBar(_Base):
    def __init__(self, callback: Callable[[int, int], Any]) -> None:
        super().__init__()
        self._callback = callback

    def draw(self, done: int, total: int) -> None:
        if self._accept(done, total):
            self._callback(done, total)

    def finish(self) -> None:
        pass


def _notebook() -> Any:
    """IPython's display functions when running in a Jupyter kernel."""
    ipython = sys.modules.get("IPython")
    if ipython is None:
        return None
    try:
        shell = ipython.get_ipython()
        if shell is None or type(shell).__name__ != "ZMQInteractiveShell":
            return None
        from IPython.display import (  # type: ignore[import-not-found, unused-ignore]
            HTML,
            display,
        )

        return display, HTML
    except Exception:
        return None


def bar_for(progress: bool | Callable[[int, int], Any]) -> Bar | None:
    """The bar ``progress`` asks for, if the output can show one."""
    if callable(progress):
        return CallbackBar(progress)
    if not progress:
        return None
    notebook = _notebook()
    if notebook is not None:
        return NotebookBar(*notebook)
    if sys.stderr is not None and sys.stderr.isatty():
        return TerminalBar()
    return None
