#!/usr/bin/env bash
# The measurements behind the README's "Where chaoslab and the paper
# disagree": each point's figure, computed by `chaoslab run` (and
# `chaoslab uniformity`) from the examples or from specs written out below,
# and summarised with the Python standard library and jq. Prints one block
# per point; takes one to two minutes on 2 cores (the Figure 7 sweep and the
# two swarms are most of it).
#
#   scripts/paper-disagreements.sh                 # target/debug/chaoslab
#   CHAOSLAB_BIN=target/release/chaoslab scripts/paper-disagreements.sh
#
# The default binary is the test profile's (`cargo test --workspace
# --no-run` builds it; the worker is at opt-level 3 there).
set -euo pipefail

root=$(cd "$(dirname "$0")/.." && pwd)
bin=${CHAOSLAB_BIN:-$root/target/debug/chaoslab}
if [ ! -x "$bin" ]; then
    (cd "$root" && cargo test --workspace --no-run --quiet)
fi
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
run() { "$bin" run "$1" 2>/dev/null; }
# Each summary is a small Python program: `summary NAME ARGS < result.json`.
summary() { local name=$1; shift; python3 "$work/$name.py" "$@"; }

cat >"$work/dof.py" <<'EOF'
import json, math, sys
r = json.load(sys.stdin)
s = {x["name"]: x["values"] for x in r["series"]}
l1, l3 = 0.14, 0.151
l2 = 0.48 - l3
def det3(a):
    return (a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1])
            - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
            + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0]))
smallest = math.inf
for t1, t2, t3 in zip(s["theta1"], s["theta2"], s["theta3"]):
    j = [[l1 * math.cos(t1), l2 * math.cos(t2), l3 * math.cos(t3), 0.0],
         [-l1 * math.sin(t1), -l2 * math.sin(t2), -l3 * math.sin(t3), -1.0],
         [1.0, 0.0, 0.0, 0.0]]
    gram = [[sum(a * b for a, b in zip(p, q)) for q in j] for p in j]
    smallest = min(smallest, det3(gram))
c = r["diagnostics"]["constraints"]
print(f"{len(s['theta1'])} samples: det(Phi_q Phi_q^T) >= {smallest:.4g}, so Phi_q has rank 3 "
      f"throughout and 4 coordinates - 3 constraints = 1 free coordinate")
print(f"constraint residuals over the run: {c['max_position_residual_m']:.1e} m, "
      f"{c['max_velocity_residual_m_per_s']:.1e} m/s")
EOF

cat >"$work/peak.py" <<'EOF'
import json, sys
label, threshold = sys.argv[1], float(sys.argv[2])
r = json.load(sys.stdin)
F, L = r["axes"][0]["values"], r["L"]
top = max(L)
print(f"{label}: L > {threshold:g} at {sum(l > threshold for l in L)} of {len(L)} F, "
      f"max L = {top:.3g} (F = {F[L.index(top)]:.3f})")
EOF

cat >"$work/speed.py" <<'EOF'
import json, sys
r = json.load(sys.stdin)
s = {x["name"]: x["values"] for x in r["series"]}
print(f"{sys.argv[1]:>4} r/min, l3 = {sys.argv[2]:5}: 7 s from rest: max |x4_dot| "
      f"{max(map(abs, s['x4_dot'])):5.1f} m/s, kinetic energy {s['energy'][0]:5.1f} J -> max "
      f"{max(s['energy']):6.1f} J, max |motor torque| {max(map(abs, s['torque'])):7.1f} N m")
EOF

cat >"$work/symmetry.py" <<'EOF'
import json, sys
a, b = ({x["name"]: x["values"] for x in json.load(open(f))["series"]} for f in sys.argv[1:])
dx = max(abs(x - y) for x, y in zip(a["x4"], b["x4"]))
dv = max(abs(4 * x - y) for x, y in zip(a["x4_dot"], b["x4_dot"]))
print(f"300 vs 1200 r/min over the same 2 crank revolutions: max |x4 difference| = {dx:.1e} m, "
      f"max |4 x4_dot(300) - x4_dot(1200)| = {dv:.1e} m/s")
EOF

cat >"$work/flat.py" <<'EOF'
import json, sys
r = json.load(sys.stdin)
w, l3, L = r["axes"][0]["values"], r["axes"][1]["values"], r["L"]
column = lambda j: [L[i * len(l3) + j] for i in range(len(w))]
spread = max(max(column(j)) - min(column(j)) for j in range(len(l3)))
means = [sum(column(j)) / len(w) for j in range(len(l3))]
print(f"fig7-five-bar-sweep ({len(w)} speeds x {len(l3)} l3): L from {min(L):.3f} to {max(L):.3f}; "
      f"at fixed l3 it moves by at most {spread:.3f} over speed, while its mean over speeds goes "
      f"from {means[0]:.3f} (l3 = {l3[0]}) to {means[-1]:.3f} (l3 = {l3[-1]})")
EOF

cat >"$work/contrast.py" <<'EOF'
import json, sys
r = json.load(sys.stdin)
w, L = r["axes"][0]["values"], r["L"]
ratios = [L[2 * i + 1] / L[2 * i] for i in range(len(w))]
print(f"slider_viscous = {sys.argv[1]} N s/m: L(l3 = 0.151) / L(l3 = 0.06) at "
      + ", ".join(f"{v:g}" for v in w) + " r/min: " + ", ".join(f"{q:.2f}" for q in ratios))
EOF

cat >"$work/apart.py" <<'EOF'
import json, sys
a, b = ({x["name"]: x["values"] for x in json.load(open(f))["series"]}["x4"] for f in sys.argv[1:])
gaps = [abs(x - y) for x, y in zip(a, b)]
first = next((i for i, g in enumerate(gaps) if g > 0), None)
print(f"preset vs decimals: max |x4 difference| over 1 s = {max(gaps):.2g} m, "
      f"first differing sample: {first} of {len(gaps)}")
EOF

cat >"$work/optima.py" <<'EOF'
import json, sys
r = json.load(sys.stdin)
pairs = zip(r["axes"][0]["values"], r["L"])
print("the paper's optima, l3 = 0.0592 m: " + ", ".join(f"L({w} r/min) = {l:.3f}" for w, l in pairs))
EOF

cat >"$work/window.py" <<'EOF'
import json, sys
r = json.load(sys.stdin)
pairs = zip(r["axes"][0]["values"], r["L"])
print("l3 = 0.0388 m: " + ", ".join(f"L({w:g} r/min) = {l:.2g}" for w, l in pairs))
EOF

cat >"$work/best.py" <<'EOF'
import json, sys
b = json.load(sys.stdin)["best"]
print(f"{sys.argv[1]}: L = {b['L']:.3g} at {b['params']['omega_rpm']:.1f} r/min, "
      f"l3 = {b['params']['l3']:.4f} m")
EOF

echo "binary: $bin"
echo "load before: $(uptime | sed 's/.*load average/load average/')"

echo
echo "== 1. One degree of freedom, not five"
# Figure 8b's simulation with the angles sampled.
jq '.observables = ["t", "theta1", "theta2", "theta3", "x4"]' \
    "$root/examples/fig8-five-bar-1200rpm-l3-0.151.json" >"$work/dof.json"
run "$work/dof.json" | summary dof

echo
echo "== 2. L is not bounded by 1"
python3 -c 'print("\n".join(f"{i / 10},{j / 10}" for i in range(10) for j in range(10)))' \
    >"$work/lattice.csv"
"$bin" uniformity "$work/lattice.csv" |
    jq -r '"10 x 10 lattice: L = \(.L) (the formula (m/(m-1))^2 gives \((10 / 9) * (10 / 9)))"'
jq '.base.time = {"transient": 0, "duration": 100, "unit": "periods"} | .base.sampling = {"poincare": true} | del(.bifurcation)' \
    "$root/examples/fig3-duffing-bifurcation.json" >"$work/short.json"
run "$work/short.json" |
    summary peak "Duffing, Poincare points of the first 100 forcing periods from rest" 1

echo
echo "== 3. The forcing period: cos t (period 2 pi), not cos 2t (period pi)"
echo "(4000 every-step samples after 300 forcing periods, F = 0.2 .. 1.0 step 0.002)"
run "$root/examples/fig3-duffing-uniformity.json" | summary peak "w = 1" 0.1
jq '.base.model.w = 2 | .base.time = {"transient": 300, "duration": 80, "unit": "periods"} | .base.sampling = {"count": 4000}' \
    "$root/examples/fig3-duffing-uniformity.json" >"$work/w2.json"
run "$work/w2.json" | summary peak "w = 2" 0.1
# The largest of those, after ten times the transient.
jq '.base.time = {"transient": 3000, "duration": 200, "unit": "periods"} | .base.sampling = {"poincare": true} | .axes = [{"param": "F", "values": [0.682]}] | .bifurcation = {"observable": "x", "max_points": 200}' \
    "$work/w2.json" >"$work/w2-long.json"
run "$work/w2-long.json" |
    jq -r '.points[0].bifurcation | "w = 2, F = 0.682, 200 Poincare points after 3000 periods: x spans \(max - min)"'

echo
echo "== 4. 1200 r/min is beyond the platform's 40 to 400 r/min"
for rpm in 400 1200; do
    for l3 in 0.06 0.151; do
        jq --argjson rpm "$rpm" '.model.omega_rpm = $rpm | .time = {"transient": 0, "duration": 7}' \
            "$root/examples/fig8-five-bar-1200rpm-l3-$l3.json" >"$work/speed.json"
        run "$work/speed.json" | summary speed "$rpm" "$l3"
    done
done

echo
echo "== 5. The crank-speed symmetry"
for rpm in 300 1200; do
    cat >"$work/sym$rpm.json" <<EOF
{ "kind": "simulate",
  "model": { "type": "five_bar", "omega_rpm": $rpm, "l3": 0.151, "total_length": 0.48 },
  "integrator": { "method": "dopri5", "rtol": 1e-12, "atol": 1e-12 },
  "time": { "transient": 0, "duration": 2, "unit": "periods" },
  "sampling": { "count": 200 },
  "observables": ["t", "x4", "x4_dot"] }
EOF
    run "$work/sym$rpm.json" >"$work/sym$rpm.out"
done
summary symmetry "$work/sym300.out" "$work/sym1200.out"
run "$root/examples/fig7-five-bar-sweep.json" | summary flat
# The paper's two Figure 8 lengths at six speeds, without and with slider
# friction (a force with a time scale of its own, which breaks the symmetry).
for friction in 0 0.1; do
    jq --argjson c "$friction" '{kind: "sweep", base: (.base | .model.slider_viscous = $c),
            axes: [{param: "omega_rpm", values: [40, 100, 200, 400, 800, 1200]}, {param: "l3", values: [0.06, 0.151]}]}' \
        "$root/examples/fig7-five-bar-sweep.json" >"$work/friction.json"
    run "$work/friction.json" | summary contrast "$friction"
done

echo
echo "== 6. The PSO optima"
jq '{kind: "sweep", base: .base, axes: [{param: "omega_rpm", values: [292.325, 391.255]}, {param: "l3", values: [0.0592]}]}' \
    "$root/examples/fig10-pso-minimize.json" >"$work/optima.json"
run "$work/optima.json" | summary optima
for example in fig10-pso-minimize fig11-pso-maximize; do
    run "$root/examples/$example.json" | summary best "$example"
done
# The minimiser's l3 at five speeds across the platform's range.
jq '{kind: "sweep", base: .base, axes: [{param: "omega_rpm", values: [40, 100, 200, 300, 400]}, {param: "l3", values: [0.038810993232732405]}]}' \
    "$root/examples/fig10-pso-minimize.json" >"$work/window.json"
run "$work/window.json" | summary window

echo
echo "== 7. The paper's Baumgarte constants: the preset and the decimals"
# 1 s at 1200 r/min on RK4 h = 1e-5: the preset (alpha = 1/h, beta =
# sqrt(1/h) as doubles) against 1e5 and sqrt(1e5) written as decimals.
for constants in '{"preset": "paper"}' '{"alpha": 1e5, "beta": 316.22776601683796}'; do
    jq --argjson c "$constants" '.integrator = {method: "rk4", step: 1e-5, stabilisation: ({type: "baumgarte"} + $c)}
            | .time = {transient: 0, duration: 1} | .sampling = {count: 1000} | .observables = ["t", "x4"]' \
        "$root/examples/fig8-five-bar-1200rpm-l3-0.151.json" >"$work/baumgarte.json"
    run "$work/baumgarte.json" >"$work/baumgarte-$(echo "$constants" | cut -c3-7).out"
done
summary apart "$work/baumgarte-prese.out" "$work/baumgarte-alpha.out"

echo
echo "load after: $(uptime | sed 's/.*load average/load average/')"
