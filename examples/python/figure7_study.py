#!/usr/bin/env python3
"""Figure 7 on a chaoslab server: the five-bar's L over crank speed and l3.

Submits examples/fig7-five-bar-sweep.json (37 speeds x 11 values of l3),
follows it with a progress bar, reads the grid as a DataFrame and draws L
as a heat map (matplotlib). `--reduced` runs a 3 x 3 grid with short
transients, as CI does; the full grid takes about 30 s of a quiet 2-core
machine.

    pip install './clients/python[pandas]' matplotlib
    chaoslab serve &                    # or CHAOSLAB_URL=http://lab-server:8080
    python examples/python/figure7_study.py -o figure7.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from chaoslab import Client  # noqa: E402

HERE = Path(__file__).resolve().parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--server", help="the server's URL (default: CHAOSLAB_URL)")
    parser.add_argument("--token", help="its bearer token (default: CHAOSLAB_TOKEN)")
    parser.add_argument("--reduced", action="store_true", help="a 3 x 3 grid, for CI")
    parser.add_argument("-o", "--output", default="figure7.png", help="the heat map (PNG)")
    args = parser.parse_args()

    spec = json.loads((HERE.parent / "fig7-five-bar-sweep.json").read_text())
    if args.reduced:
        spec["axes"][0]["count"] = 3
        spec["axes"][1]["count"] = 3
        spec["base"]["time"] = {"transient": 2, "duration": 10, "unit": "periods"}
        spec["base"]["sampling"] = {"count": 1000}

    client = Client(args.server, args.token)
    job = client.submit(spec)
    print(f"job {job.id} submitted to {client.url}")
    result = job.wait()  # a progress bar on a terminal; raises if the job failed

    grid = result.to_pandas("grid")
    speed, l3 = grid.columns[0], grid.columns[1]  # "omega_rpm (r/min)", "l3 (m)"
    heat = grid.pivot(index=l3, columns=speed, values="L")
    print(heat.round(3).to_string())

    figure, axes = plt.subplots(figsize=(8, 4.5))
    mesh = axes.pcolormesh(heat.columns, heat.index, heat.to_numpy(), shading="nearest")
    figure.colorbar(mesh, ax=axes, label="uniformity L")
    axes.set_xlabel(speed)
    axes.set_ylabel(l3)
    axes.set_title("Figure 7: L of the five-bar mechanism")
    figure.tight_layout()
    figure.savefig(args.output, dpi=120)
    print(f"heat map written to {args.output}")


if __name__ == "__main__":
    main()
