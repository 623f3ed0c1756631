#!/usr/bin/env python3
"""Peak RSS of `chaoslab serve` while four clients read one large result.

Runs a logistic simulation of 10^6 samples (a result of about 68 MB of
JSON, stored gzip-compressed), then reads /v1/jobs/ID/result four times in
parallel without Accept-Encoding (the server decompresses as it streams)
and prints the growth of VmHWM over VmRSS before the reads
(docs/BENCHMARKS.md). Standard library only.

    python3 scripts/bench-result-reads.py BINARY
"""
import json
import os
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


def main():
    work = tempfile.mkdtemp()
    server = subprocess.Popen(
        [sys.argv[1], "serve", "--bind", "127.0.0.1:0", "--database", work + "/db", "--slots", "1"],
        stdout=subprocess.PIPE, stderr=open(work + "/log", "w"))
    try:
        api = server.stdout.readline().decode().split("listening on ")[1].strip()

        def call(method, path, data=None):
            request = urllib.request.Request(api + path, data=data, method=method,
                                             headers={"Content-Type": "application/json"})
            with urllib.request.urlopen(request) as response:
                return json.load(response)

        spec = {"kind": "simulate", "model": {"type": "logistic", "r": 3.9},
                "time": {"transient": 0, "duration": 1000000}, "sampling": {"every": 1},
                "observables": ["n", "x", "x_next"]}
        job = call("POST", "/v1/jobs", json.dumps(spec).encode())["id"]
        while call("GET", "/v1/jobs/" + job)["status"] != "succeeded":
            time.sleep(0.1)
        time.sleep(0.5)
        before = status(server.pid, "VmRSS")
        sizes = []

        def read():
            with urllib.request.urlopen(api + "/v1/jobs/" + job + "/result") as response:
                size = 0
                while chunk := response.read(1 << 20):
                    size += len(chunk)
                sizes.append(size)

        readers = [threading.Thread(target=read) for _ in range(4)]
        started = time.time()
        for t in readers:
            t.start()
        for t in readers:
            t.join()
        grown = status(server.pid, "VmHWM") - before
        print(f"result {sizes[0] / 1e6:.1f} MB; 4 parallel reads in {time.time() - started:.1f} s: "
              f"peak RSS growth +{grown // 1024} MiB (RSS before {before // 1024} MiB); "
              f"load {os.getloadavg()}")
    finally:
        server.terminate()
        server.wait()
        shutil.rmtree(work)


if __name__ == "__main__":
    main()
