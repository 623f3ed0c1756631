"""An incremental ``text/event-stream`` parser.

The WHATWG rules that matter for chaoslab's streams: ``event``, ``data``
(several lines joined by newlines), ``id``, comments, CRLF or LF line
ends. An event without data is not dispatched but still sets the id to
resume from, as an ``EventSource`` keeps it.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class Event:
    kind: str
    id: str | None
    data: str


class Parser:
    def __init__(self, last_id: str | None = None) -> None:
        self.last_id = last_id
        self._kind = ""
        self._id: str | None = None
        self._data: list[str] = []
        self._has_data = False

    def line(self, raw: bytes) -> Event | None:
        """Feeds one line (with or without its end); returns a completed event."""
        text = raw.decode("utf-8", "replace").rstrip("\n").rstrip("\r")
        if text == "":
            kind, event_id, data, has_data = self._kind, self._id, self._data, self._has_data
            self._kind, self._id, self._data, self._has_data = "", None, [], False
            if event_id is not None:
                self.last_id = event_id
            if not has_data:
                return None
            return Event(kind or "message", event_id, "\n".join(data))
        if text.startswith(":"):
            return None
        field, _, value = text.partition(":")
        if value.startswith(" "):
            value = value[1:]
        if field == "event":
            self._kind = value
        elif field == "data":
            self._data.append(value)
            self._has_data = True
        elif field == "id" and "\0" not in value:
            self._id = value
        return None
