"""An incremental ``text/event-stream`` parser.

The WHATWG rules that matter for chaoslab's streams: ``event``, ``data``
(several lines joined by newlines), ``id``, comments, CRLF or LF line
ends. An event without data is not dispatched but still sets the id to
resume from, as an ``EventSource`` keeps it.

Its memory is bounded whatever the server sends: the reader hands it lines
of at most :data:`MAX_LINE_BYTES` (a longer one is an error, not two lines),
and an event whose data grows past :data:`MAX_EVENT_BYTES` before its blank
line is an error too. Each byte is looked at once.
"""

from __future__ import annotations

from dataclasses import dataclass

#: Longest line of an event stream read (the server's are under 1 KiB).
MAX_LINE_BYTES = 64 * 1024
#: Most data one event may carry.
MAX_EVENT_BYTES = 1024 * 1024


class StreamError(ValueError):
    """An event stream that breaks the bounds above."""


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
        self._data_bytes = 0
        self._has_data = False

    def line(self, raw: bytes) -> Event | None:
        """Feeds one line (with or without its end); returns a completed event.

        Raises :class:`StreamError` for a line longer than MAX_LINE_BYTES
        (``raw`` without its end that long) or an event past MAX_EVENT_BYTES.
        """
        if len(raw) >= MAX_LINE_BYTES and not raw.endswith(b"\n"):
            raise StreamError(f"an event-stream line is longer than {MAX_LINE_BYTES} bytes")
        text = raw.decode("utf-8", "replace").rstrip("\n").rstrip("\r")
        if text == "":
            kind, event_id, data, has_data = self._kind, self._id, self._data, self._has_data
            self._kind, self._id, self._data, self._has_data = "", None, [], False
            self._data_bytes = 0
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
            self._data_bytes += len(value) + 1
            if self._data_bytes > MAX_EVENT_BYTES:
                raise StreamError(f"an event carries more than {MAX_EVENT_BYTES} bytes of data")
            self._data.append(value)
            self._has_data = True
        elif field == "id" and "\0" not in value:
            self._id = value
        return None
