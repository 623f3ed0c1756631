#!/usr/bin/env python3
"""The table of the README's indicator study, from the results of
scripts/indicator-study.sh (standard library only).

A point counts as chaotic by L when L > 1e-3, by the largest exponent when
it exceeds 0.01 per time unit (or per revolution for the five-bar), by the
0-1 test when K > 0.5."""
import json
import math
import statistics
import sys

out = sys.argv[1]
load = lambda name: json.load(open(f"{out}/{name}.json"))

every = load("indicators-duffing-fig3b")
section = load("indicators-duffing-poincare")
F = every["axes"][0]["values"]
L = every["L"]
lam = [e[0] for e in every["indicators"]["lyapunov"]]
lam_sum = [e[0] + e[1] for e in every["indicators"]["lyapunov"]]
K_every = every["indicators"]["zero_one"]
L_section = section["L"]
K_section = section["indicators"]["zero_one"]
lam_section = [e[0] for e in section["indicators"]["lyapunov"]]
n = len(F)

chaos = {
    "L (every step)": [v > 1e-3 for v in L],
    "largest exponent": [v > 0.01 for v in lam],
    "K (every step)": [v > 0.5 for v in K_every],
    "L (Poincare)": [v > 1e-3 for v in L_section],
    "K (Poincare)": [v > 0.5 for v in K_section],
}
reference = chaos["largest exponent"]
print(f"Duffing, {n} values of F in [{F[0]}, {F[-1]}], {every['failed'] + section['failed']} failed")
print("| indicator | chaotic F values | agrees with the exponent |")
print("| --- | --- | --- |")
for name, flags in chaos.items():
    agree = sum(a == b for a, b in zip(flags, reference))
    print(f"| {name} | {sum(flags)} | {agree} of {n} |")
print(f"max |l1 + l2 + r| over the grid: {max(abs(s + 1.0) for s in lam_sum):.1e}")
for f in [0.3, 0.366, 0.4, 0.464, 0.482, 0.492, 0.52, 0.6, 0.64, 0.7, 0.9]:
    i = min(range(n), key=lambda j: abs(F[j] - f))
    print(
        f"F = {F[i]:.3f}: L = {L[i]:.3g}, l1 = {lam[i]:+.4f}, K every step = {K_every[i]:.2f}, "
        f"L Poincare = {L_section[i]:.3g}, K Poincare = {K_section[i]:.2f}, l1 (1000 periods) = {lam_section[i]:+.4f}"
    )
disagree = [F[i] for i in range(n) if chaos["K (Poincare)"][i] != reference[i]]
print("K (Poincare) against the exponent, disagreeing at F =", ", ".join(f"{f:.3f}" for f in disagree))

bar = load("indicators-five-bar-fig7")
speeds, lengths = bar["axes"][0]["values"], bar["axes"][1]["values"]
L = bar["L"]
lyap = bar["indicators"]["lyapunov"]
K = bar["indicators"]["zero_one"]
m = len(lengths)
omega = [2 * math.pi * speeds[i // m] / 60 for i in range(len(L))]
per_s = [e[0] for e in lyap]
per_rev = [per_s[i] * 2 * math.pi / omega[i] for i in range(len(L))]


def corr(a, b):
    ma, mb = statistics.mean(a), statistics.mean(b)
    cov = sum((x - ma) * (y - mb) for x, y in zip(a, b))
    return cov / math.sqrt(sum((x - ma) ** 2 for x in a) * sum((y - mb) ** 2 for y in b))


print(f"\nFive-bar, {len(speeds)} speeds x {m} lengths, {bar['failed']} failed, frictionless")
print(f"max |l1 + l2| over the grid: {max(abs(e[0] + e[1]) for e in lyap):.1e} 1/s")
print("| l3 (m) | L | l1 (1/s) | l1 per revolution | K |")
print("| --- | --- | --- | --- | --- |")
for j, l3 in enumerate(lengths):
    idx = [i for i in range(len(L)) if i % m == j]
    rng = lambda v: f"{statistics.mean(v[i] for i in idx):.3g} ({min(v[i] for i in idx):.3g} to {max(v[i] for i in idx):.3g})"
    print(f"| {l3:.3f} | {rng(L)} | {min(per_s[i] for i in idx):.2g} to {max(per_s[i] for i in idx):.3g} | {rng(per_rev)} | {rng(K)} |")
print(f"correlations: L with l1 per second {corr(L, per_s):+.2f}, with l1 per revolution {corr(L, per_rev):+.2f}, "
      f"with K {corr(L, K):+.2f}; l1 per second with the crank speed {corr(per_s, omega):+.2f}")
print(f"points chaotic by L: {sum(v > 1e-3 for v in L)}, by l1: {sum(v > 0.01 for v in per_rev)}, by K: {sum(v > 0.5 for v in K)} of {len(L)}")
