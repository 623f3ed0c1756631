#!/usr/bin/env python3
"""POSTs one body COUNT times to a chaoslab server, CONNECTIONS at a time.

The benchmarks' load generator where curl is too slow (curl -Z reaches
about 600 submissions/s on 2 cores, less than the queue drains): keep-alive
connections written with asyncio and nothing else, so it needs no package.
Every answer must be 202 (or 200, a replayed Idempotency-Key never sent
here); the first other answer stops the run with its status and body.

    post-many.py URL BODY_FILE COUNT [CONNECTIONS]

Prints `N submissions in S s: R/s` on stdout.
"""

import asyncio
import sys
import time
from urllib.parse import urlsplit


async def one_connection(host, port, request, todo, failures):
    reader = writer = None
    try:
        while todo[0] > 0 and not failures:
            todo[0] -= 1
            if writer is None:
                reader, writer = await asyncio.open_connection(host, port)
            writer.write(request)
            status_line = await reader.readline()
            if not status_line:
                # The server closed an idle keep-alive connection: again.
                writer.close()
                reader = writer = None
                todo[0] += 1
                continue
            status = int(status_line.split()[1])
            length = 0
            close = False
            while True:
                line = await reader.readline()
                if line in (b"\r\n", b"\n", b""):
                    break
                name, _, value = line.decode("latin-1").partition(":")
                name = name.strip().lower()
                if name == "content-length":
                    length = int(value.strip())
                elif name == "connection" and value.strip().lower() == "close":
                    close = True
            body = await reader.readexactly(length) if length else b""
            if status not in (200, 202):
                failures.append(f"{status}: {body[:500].decode('utf-8', 'replace')}")
                return
            if close:
                writer.close()
                reader = writer = None
    finally:
        if writer is not None:
            writer.close()


async def main():
    url, body_file, count = sys.argv[1], sys.argv[2], int(sys.argv[3])
    connections = int(sys.argv[4]) if len(sys.argv) > 4 else 32
    parts = urlsplit(url)
    with open(body_file, "rb") as f:
        body = f.read()
    request = (
        f"POST {parts.path or '/'} HTTP/1.1\r\nhost: {parts.netloc}\r\n"
        f"content-type: application/json\r\ncontent-length: {len(body)}\r\n\r\n"
    ).encode() + body
    todo = [count]
    failures = []
    started = time.monotonic()
    await asyncio.gather(
        *(
            one_connection(parts.hostname, parts.port or 80, request, todo, failures)
            for _ in range(connections)
        )
    )
    seconds = time.monotonic() - started
    if failures:
        print(f"a submission failed: {failures[0]}", file=sys.stderr)
        sys.exit(1)
    print(f"{count} submissions in {seconds:.2f} s: {count / seconds:.0f}/s")


asyncio.run(main())
