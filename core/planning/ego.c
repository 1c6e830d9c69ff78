/* The EGO optimiser's cost and gradient, compiled (core/planning/ego.py, EgoPlanner._optimise): the
 * same numbers, bit for bit, as the numpy cost of that method, which stays the reference and the
 * fallback. Built at first use by core/native.py (-O2 -std=c99: in ISO C mode gcc does not
 * contract a * b + c into a fused multiply-add, so each product and each sum below rounds on its
 * own, as numpy's element-wise ufuncs do).
 *
 * Each block below is one numpy statement of the reference, element by element in its order:
 * the gradient passes (g[3:] += gj, then g[2:-1] -= 3 gj, ...) run one after the other over the
 * whole array, as the statements do. Two things are numpy's own and are matched as this build
 * of numpy does them (core/planning/ego.py checks the compiled cost against the numpy one when
 * it loads, and falls back on any difference):
 * - np.einsum("pd,pd->p", a, b) over three columns sums (a0 b0 + a2 b2) + a1 b1 (its 2-lane
 *   SIMD accumulation);
 * - np.bincount adds a bin's weights in the order they come, from 0.
 * The four sums of squares (jerk, collision, speed, acceleration) are left to np.sum in Python,
 * over the arrays written here, so that their pairwise summation is numpy's own.
 */
#include <math.h>
#include <stdint.h>
#include <string.h>

typedef int64_t ts_i;

static double ts_dot3(const double *a, const double *b)
{
    double s0 = a[0] * b[0];
    double s2 = a[2] * b[2];
    double s1 = a[1] * b[1];
    double s = s0 + s2;
    return s + s1;
}

static double ts_max0(double v) /* np.maximum(v, 0.0): NaN stays NaN */
{
    return (v > 0.0 || v != v) ? v : 0.0;
}

/* x: the free control points ((m - 6) x 3); base: all m control points (m x 3), of which the
 * first and last three are fixed; pairs: idx (np), pp and pv (np x 3); scalars as the reference
 * computes them in Python (c2ks = 2 ks, ckc = -kc / sf, cv = kd 4 / vm2 / dt, dt2 = dt ** 2,
 * ca = kd 4 / am2 / dt ** 2). Work: qq (m x 3), vel (m - 1 x 3), acc (m - 2 x 3), bins (3 m).
 * Out: g (m x 3) the gradient over all control points; jerk2 (m - 3 x 3), fval (np), ev2 (m - 1),
 * ea2 (m - 2) the terms whose sums make the cost. */
void ts_ego_cost(const double *x, const double *base, ts_i m, const ts_i *idx, const double *pp,
                 const double *pv, ts_i np_, double sf, double c2ks, double ckc, double dt, double vm2,
                 double cv, double dt2, double am2, double ca, double *qq, double *vel, double *acc,
                 double *bins, double *g, double *jerk2, double *fval, double *ev2, double *ea2)
{
    const ts_i n = 3 * m;
    ts_i i, j;

    memcpy(qq, base, (size_t)n * sizeof(double));
    memcpy(qq + 9, x, (size_t)(3 * (m - 6)) * sizeof(double));
    for (i = 0; i < n; i++) g[i] = 0.0;

    /* jerk = qq[3:] - 3 qq[2:-1] + 3 qq[1:-2] - qq[:-3]; jerk2 = jerk * jerk; gj = 2 ks jerk */
    for (i = 0; i < 3 * (m - 3); i++) {
        double a = 3.0 * qq[i + 6];
        double b = 3.0 * qq[i + 3];
        double jk = ((qq[i + 9] - a) + b) - qq[i];
        jerk2[i] = jk * jk;
        acc[i] = c2ks * jk; /* gj, in acc's buffer (m - 2 >= m - 3 rows) until the jerk passes end */
    }
    for (i = 0; i < 3 * (m - 3); i++) g[i + 9] = g[i + 9] + acc[i];       /* g[3:] += gj */
    for (i = 0; i < 3 * (m - 3); i++) g[i + 6] = g[i + 6] - 3.0 * acc[i]; /* g[2:-1] -= 3 gj */
    for (i = 0; i < 3 * (m - 3); i++) g[i + 3] = g[i + 3] + 3.0 * acc[i]; /* g[1:-2] += 3 gj */
    for (i = 0; i < 3 * (m - 3); i++) g[i] = g[i] - acc[i];               /* g[:-3] -= gj */

    if (np_ > 0) {
        for (i = 0; i < n; i++) bins[i] = 0.0;
        for (j = 0; j < np_; j++) {
            double t[3], d, xx, fv, dv, c;
            const double *q = qq + 3 * idx[j];
            for (int k = 0; k < 3; k++) t[k] = q[k] - pp[3 * j + k];
            d = ts_dot3(t, pv + 3 * j);
            xx = (sf - d) / sf;
            if (xx > 0.0) {
                if (xx <= 1.0) {
                    fv = pow(xx, 3.0);
                    dv = (3.0 * xx) * xx;
                } else {
                    double a = (3.0 * xx) * xx;
                    double b = 3.0 * xx;
                    fv = (a - b) + 1.0;
                    dv = (6.0 * xx) - 3.0;
                }
            } else {
                fv = 0.0;
                dv = 0.0;
            }
            fval[j] = fv;
            c = ckc * dv;
            for (int k = 0; k < 3; k++) bins[3 * idx[j] + k] += c * pv[3 * j + k];
        }
        for (i = 0; i < n; i++) g[i] = g[i] + bins[i];
    }

    for (i = 0; i < m - 1; i++) { /* vel = diff(qq) / dt; ev = max(|vel|^2 / vm2 - 1, 0) */
        double ev, c;
        for (int k = 0; k < 3; k++) vel[3 * i + k] = (qq[3 * (i + 1) + k] - qq[3 * i + k]) / dt;
        ev = ts_max0(ts_dot3(vel + 3 * i, vel + 3 * i) / vm2 - 1.0);
        ev2[i] = ev * ev;
        c = cv * ev;
        for (int k = 0; k < 3; k++) vel[3 * i + k] = c * vel[3 * i + k]; /* gv in vel's place */
    }
    for (i = 0; i < 3 * (m - 1); i++) g[i + 3] = g[i + 3] + vel[i]; /* g[1:] += gv */
    for (i = 0; i < 3 * (m - 1); i++) g[i] = g[i] - vel[i];         /* g[:-1] -= gv */

    for (i = 0; i < m - 2; i++) { /* acc = (qq[2:] - 2 qq[1:-1] + qq[:-2]) / dt2 */
        double ea, c;
        for (int k = 0; k < 3; k++) {
            double b = 2.0 * qq[3 * (i + 1) + k];
            acc[3 * i + k] = ((qq[3 * (i + 2) + k] - b) + qq[3 * i + k]) / dt2;
        }
        ea = ts_max0(ts_dot3(acc + 3 * i, acc + 3 * i) / am2 - 1.0);
        ea2[i] = ea * ea;
        c = ca * ea;
        for (int k = 0; k < 3; k++) acc[3 * i + k] = c * acc[3 * i + k]; /* ga in acc's place */
    }
    for (i = 0; i < 3 * (m - 2); i++) g[i + 6] = g[i + 6] + acc[i];       /* g[2:] += ga */
    for (i = 0; i < 3 * (m - 2); i++) g[i + 3] = g[i + 3] - 2.0 * acc[i]; /* g[1:-1] -= 2 ga */
    for (i = 0; i < 3 * (m - 2); i++) g[i] = g[i] + acc[i];               /* g[:-2] += ga */
}
