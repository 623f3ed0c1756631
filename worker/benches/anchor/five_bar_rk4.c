/* The plain C loop chaoslab's five-bar lanes are measured against
 * (docs/BENCHMARKS.md, "Sweeps in SIMD lanes"; run by `cargo bench -p
 * chaoslab-worker --bench lanes`, which builds this file with
 * `gcc -O3 -march=native`).
 *
 * The paper's formulation, written the direct way: the 7 x 7 system
 *
 *   [ M     Phi_q^T ] [ q'' ]   [ Q - h                                  ]
 *   [ Phi_q 0       ] [ mu  ] = [ gamma - 2 alpha Phi' - beta^2 Phi      ]
 *
 * (mass matrix, constraint Jacobian, Baumgarte right-hand side with
 * alpha = 1/h, beta = sqrt(1/h)) solved by Gaussian elimination with
 * partial pivoting at each of RK4's four stages, frictionless, no applied
 * torques, Table 1 masses in proportion to the lengths as chaoslab's
 * defaults have them, l2 = 0.48 - l3. The state carries the same work
 * integrals as chaoslab's (motor work, applied-torque work, friction work,
 * exchanged energy). One simulation after another, one thread.
 *
 * Usage: five_bar_rk4 POINTS STEPS H RPM L3_FROM L3_TO
 * Prints the loop's own wall time (s) on the first line, then one line per
 * point: l3, final x4, final crank-motor work. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#define LEN 12

typedef struct {
    double l1, l2, l3, m4, omega;
    double m11, m22, m33, a12, a13, a23;
    double two_alpha, beta_sq;
} mech;

static mech make(double l3, double rpm, double h) {
    const double l1t = 0.14, l2t = 0.32, l3t = 0.16;
    const double m1t = 0.131, m2t = 0.3, m3t = 0.15;
    const double j1t = 4.684e-5, j2t = 1.0706e-4, j3t = 5.353e-5;
    mech k;
    double l1 = l1t, l2 = 0.48 - l3;
    double m1 = m1t * l1 / l1t, m2 = m2t * l2 / l2t, m3 = m3t * l3 / l3t;
    double j1 = j1t * l1 / l1t, j2 = j2t * l2 / l2t, j3 = j3t * l3 / l3t;
    k.l1 = l1;
    k.l2 = l2;
    k.l3 = l3;
    k.m4 = 0.698;
    k.omega = rpm * 2.0 * M_PI / 60.0;
    k.m11 = m1 * l1 * l1 / 4.0 + j1 + (m2 + m3) * l1 * l1;
    k.m22 = m2 * l2 * l2 / 4.0 + j2 + m3 * l2 * l2;
    k.m33 = m3 * l3 * l3 / 4.0 + j3;
    k.a12 = (m2 / 2.0 + m3) * l1 * l2;
    k.a13 = (m3 / 2.0) * l1 * l3;
    k.a23 = (m3 / 2.0) * l2 * l3;
    k.two_alpha = 2.0 / h;
    k.beta_sq = 1.0 / h;
    return k;
}

/* Solves A x = b in place (x in b) by Gaussian elimination with partial
 * pivoting. */
static void gauss7(double a[7][7], double b[7]) {
    for (int c = 0; c < 7; c++) {
        int p = c;
        for (int r = c + 1; r < 7; r++)
            if (fabs(a[r][c]) > fabs(a[p][c])) p = r;
        if (p != c) {
            for (int j = 0; j < 7; j++) {
                double t = a[c][j];
                a[c][j] = a[p][j];
                a[p][j] = t;
            }
            double t = b[c];
            b[c] = b[p];
            b[p] = t;
        }
        for (int r = c + 1; r < 7; r++) {
            double f = a[r][c] / a[c][c];
            for (int j = c; j < 7; j++) a[r][j] -= f * a[c][j];
            b[r] -= f * b[c];
        }
    }
    for (int r = 6; r >= 0; r--) {
        double s = b[r];
        for (int j = r + 1; j < 7; j++) s -= a[r][j] * b[j];
        b[r] = s / a[r][r];
    }
}

static void rhs(const mech *k, double t, const double *y, double *f) {
    double s1 = sin(y[0]), c1 = cos(y[0]);
    double s2 = sin(y[1]), c2 = cos(y[1]);
    double s3 = sin(y[2]), c3 = cos(y[2]);
    double w1 = y[4], w2 = y[5], w3 = y[6], v4 = y[7];
    /* Three sine-cosine pairs, the differences by the addition formulas,
     * as chaoslab computes them. */
    double s12 = s1 * c2 - c1 * s2, c12 = c1 * c2 + s1 * s2;
    double s13 = s1 * c3 - c1 * s3, c13 = c1 * c3 + s1 * s3;
    double s23 = s2 * c3 - c2 * s3, c23 = c2 * c3 + s2 * s3;
    double a[7][7] = {{0}};
    double b[7];
    a[0][0] = k->m11;
    a[1][1] = k->m22;
    a[2][2] = k->m33;
    a[3][3] = k->m4;
    a[0][1] = a[1][0] = k->a12 * c12;
    a[0][2] = a[2][0] = k->a13 * c13;
    a[1][2] = a[2][1] = k->a23 * c23;
    double g[3][4] = {
        {k->l1 * c1, k->l2 * c2, k->l3 * c3, 0.0},
        {-k->l1 * s1, -k->l2 * s2, -k->l3 * s3, -1.0},
        {1.0, 0.0, 0.0, 0.0},
    };
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 4; j++) {
            a[4 + i][j] = g[i][j];
            a[j][4 + i] = g[i][j];
        }
    /* Q - h: velocity terms only (frictionless, no torques). */
    b[0] = -(k->a12 * s12 * w2 * w2 + k->a13 * s13 * w3 * w3);
    b[1] = -(-k->a12 * s12 * w1 * w1 + k->a23 * s23 * w3 * w3);
    b[2] = -(-k->a13 * s13 * w1 * w1 - k->a23 * s23 * w2 * w2);
    b[3] = 0.0;
    double phi[3] = {
        k->l1 * s1 + k->l2 * s2 + k->l3 * s3,
        k->l1 * c1 + k->l2 * c2 + k->l3 * c3 - y[3],
        y[0] - k->omega * t,
    };
    double qd[4] = {w1, w2, w3, v4};
    double gamma[3] = {
        k->l1 * s1 * w1 * w1 + k->l2 * s2 * w2 * w2 + k->l3 * s3 * w3 * w3,
        k->l1 * c1 * w1 * w1 + k->l2 * c2 * w2 * w2 + k->l3 * c3 * w3 * w3,
        0.0,
    };
    for (int i = 0; i < 3; i++) {
        double rate = 0.0;
        for (int j = 0; j < 4; j++) rate += g[i][j] * qd[j];
        if (i == 2) rate -= k->omega;
        b[4 + i] = gamma[i] - k->two_alpha * rate - k->beta_sq * phi[i];
    }
    gauss7(a, b);
    for (int j = 0; j < 4; j++) {
        f[j] = y[4 + j];
        f[4 + j] = b[j];
    }
    /* Multipliers with chaoslab's sign: M q'' + Phi_q^T mu = Q - h, the
     * motor torque is -mu3. */
    double motor_power = -b[6] * w1;
    f[8] = motor_power;
    f[9] = 0.0;
    f[10] = 0.0;
    f[11] = fabs(motor_power);
}

static void simulate(const mech *k, long steps, double h, double *y) {
    double k1[LEN], k2[LEN], k3[LEN], k4[LEN], tmp[LEN];
    for (int i = 0; i < LEN; i++) y[i] = 0.0;
    y[3] = k->l1 + k->l2 + k->l3;
    y[4] = k->omega;
    y[6] = -k->l1 * k->omega / k->l3;
    for (long n = 0; n < steps; n++) {
        double t = n * h;
        rhs(k, t, y, k1);
        for (int i = 0; i < LEN; i++) tmp[i] = y[i] + 0.5 * h * k1[i];
        rhs(k, t + 0.5 * h, tmp, k2);
        for (int i = 0; i < LEN; i++) tmp[i] = y[i] + 0.5 * h * k2[i];
        rhs(k, t + 0.5 * h, tmp, k3);
        for (int i = 0; i < LEN; i++) tmp[i] = y[i] + h * k3[i];
        rhs(k, t + h, tmp, k4);
        for (int i = 0; i < LEN; i++)
            y[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    }
}

int main(int argc, char **argv) {
    if (argc != 7) {
        fprintf(stderr, "usage: %s POINTS STEPS H RPM L3_FROM L3_TO\n", argv[0]);
        return 2;
    }
    int points = atoi(argv[1]);
    long steps = atol(argv[2]);
    double h = atof(argv[3]), rpm = atof(argv[4]);
    double from = atof(argv[5]), to = atof(argv[6]);
    if (points < 1 || points > 4096 || steps < 1) return 2;
    double (*finals)[LEN] = malloc(sizeof(double[LEN]) * points);
    if (!finals) return 1;
    struct timespec start, end;
    clock_gettime(CLOCK_MONOTONIC, &start);
    for (int p = 0; p < points; p++) {
        double l3 = points == 1 ? from : from + (to - from) * p / (points - 1);
        mech k = make(l3, rpm, h);
        simulate(&k, steps, h, finals[p]);
    }
    clock_gettime(CLOCK_MONOTONIC, &end);
    printf("%.9f\n", (end.tv_sec - start.tv_sec) + 1e-9 * (end.tv_nsec - start.tv_nsec));
    for (int p = 0; p < points; p++) {
        double l3 = points == 1 ? from : from + (to - from) * p / (points - 1);
        printf("%.17g %.17g %.17g\n", l3, finals[p][3], finals[p][8]);
    }
    free(finals);
    return 0;
}
