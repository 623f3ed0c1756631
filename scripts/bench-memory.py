#!/usr/bin/env python3
"""Peak RSS of `chaoslab serve` over large analyze uploads (docs/BENCHMARKS.md).

For N parallel uploads of one body of about MB megabytes of 2-D points:
starts a fresh server with one worker, keeps that worker busy with a long
sweep so the uploads are only read, checked and queued, reads VmHWM once
every upload has its 202 (the request path), then cancels the sweep, lets
the analyses run and reads VmHWM again (the whole life of the jobs).
Growth is against VmRSS just before the uploads. Standard library only.

    python3 scripts/bench-memory.py BINARY [MB] [N ...]
"""
import json
import os
import random
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request


def status(pid, field):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise KeyError(field)


def measure(binary, body, uploads):
    work = tempfile.mkdtemp()
    server = subprocess.Popen(
        [binary, "serve", "--bind", "127.0.0.1:0", "--database", work + "/db", "--slots", "1"],
        stdout=subprocess.PIPE, stderr=open(work + "/log", "w"),
        env={**os.environ, "CHAOSLAB_LOG": "warn"})
    try:
        api = server.stdout.readline().decode().split("listening on ")[1].strip()

        def call(method, path, data=None):
            request = urllib.request.Request(api + path, data=data, method=method,
                                             headers={"Content-Type": "application/json"})
            with urllib.request.urlopen(request, timeout=600) as response:
                return json.load(response)

        sweep = {"kind": "sweep",
                 "base": {"model": {"type": "duffing"}, "integrator": {"method": "rk4", "step": 0.0628},
                          "time": {"transient": 0, "duration": 2.4e6}, "sampling": {"count": 2000}},
                 "axes": [{"param": "F", "from": 0.3, "to": 0.6, "count": 30}]}
        blocker = call("POST", "/v1/jobs", json.dumps(sweep).encode())["id"]
        while call("GET", "/v1/jobs/" + blocker)["status"] != "running":
            time.sleep(0.05)
        before = status(server.pid, "VmRSS")
        ids = []
        threads = [threading.Thread(target=lambda: ids.append(call("POST", "/v1/jobs", body)["id"]))
                   for _ in range(uploads)]
        started = time.time()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        accepted = time.time() - started
        queued = status(server.pid, "VmHWM") - before
        call("POST", f"/v1/jobs/{blocker}/cancel")
        for job in ids:
            while call("GET", "/v1/jobs/" + job)["status"] not in ("succeeded", "failed"):
                time.sleep(0.05)
        ran = status(server.pid, "VmHWM") - before
        return before, queued, ran, accepted
    finally:
        server.terminate()
        server.wait()
        shutil.rmtree(work)


def main():
    binary = sys.argv[1]
    megabytes = float(sys.argv[2]) if len(sys.argv) > 2 else 60
    counts = [int(n) for n in sys.argv[3:]] or [1, 3]
    rng = random.Random(1)
    parts, size = [], 0
    while size < megabytes * 1e6:
        point = "[%r,%r]" % (rng.random(), rng.random())
        parts.append(point)
        size += len(point) + 1
    body = ('{"kind":"analyze","scale":"unit","points":[' + ",".join(parts) + "]}").encode()
    del parts
    kib = len(body) / 1024
    print(f"body: {len(body) / 1e6:.1f} MB, {body.count(b'[') - 1} points; load {os.getloadavg()}")
    for n in counts:
        before, queued, ran, accepted = measure(binary, body, n)
        print(f"{n} upload(s): RSS before {before / 1024:.0f} MiB; accepted in {accepted:.1f} s; "
              f"peak growth queued +{queued / 1024:.0f} MiB = {queued / kib:.1f} x body; "
              f"after the jobs ran +{ran / 1024:.0f} MiB = {ran / kib:.1f} x body")


if __name__ == "__main__":
    main()
