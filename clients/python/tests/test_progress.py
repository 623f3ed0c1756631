"""The progress bars and the event-stream parser, without a server."""

from __future__ import annotations

from typing import Any

from chaoslab import progress
from chaoslab.sse import Parser


def test_the_terminal_line_shows_the_fraction_and_never_overflows() -> None:
    assert progress.line(5, 10, 1.25) == "\r[###############...............]  50.0% (5/10)    1.2 s"
    assert "100.0%" in progress.line(0, 0, 0.0)
    assert f"[{'#' * progress.WIDTH}]" in progress.line(12, 10, 0.0)


def test_a_notebook_bar_updates_one_display_in_place(monkeypatch: Any) -> None:
    shown: list[str] = []

    class Handle:
        def update(self, html: str) -> None:
            shown.append(html)

    def display(html: str, display_id: bool) -> Handle:
        assert display_id is True
        shown.append(html)
        return Handle()

    monkeypatch.setattr(progress, "_notebook", lambda: (display, lambda text: text))
    bar = progress.bar_for(True)
    assert isinstance(bar, progress.NotebookBar)
    bar.draw(3, 10)
    bar.draw(2, 10)  # behind the last one drawn: dropped
    bar.draw(1, 20)  # the total changed (a restarted job): drawn
    assert len(shown) == 3
    assert 'value="3" max="10"' in shown[1] and 'value="1" max="20"' in shown[2]


def test_no_bar_where_nothing_can_show_one(monkeypatch: Any) -> None:
    monkeypatch.setattr(progress, "_notebook", lambda: None)
    assert progress.bar_for(False) is None
    # pytest's captured stderr is no terminal.
    assert progress.bar_for(True) is None
    seen: list[tuple[int, int]] = []
    callback = progress.bar_for(lambda d, t: seen.append((d, t)))
    assert callback is not None
    callback.draw(1, 2)
    assert seen == [(1, 2)]


def test_events_are_parsed_as_an_event_source_parses_them() -> None:
    parser = Parser()
    text = b": live\n\nid: 7\nevent: progress\ndata: {\"done\":1}\n\r\nevent: final\r\ndata: a\r\ndata: b\r\n\r\nid: 9\n\n"
    events = [e for line in text.splitlines(keepends=True) if (e := parser.line(line))]
    assert [(e.kind, e.id, e.data) for e in events] == [
        ("progress", "7", '{"done":1}'),
        ("final", None, "a\nb"),
    ]
    # An event without data sets the id to resume from.
    assert parser.last_id == "9"
