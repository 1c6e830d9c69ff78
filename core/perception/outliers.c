/* The outlier filter's k-nearest-neighbour search, compiled (core/perception/outliers.py, _Index):
 * the same sorted distances, bit for bit, as the searches it stands in for, which stay the
 * reference and the fallback:
 *
 * - metric 0, scipy's cKDTree over the points in float64: ((0 + dx^2) + dy^2) + dz^2 in double
 *   (scipy's sqeuclidean_distance_double for three dimensions), then sqrt;
 * - metric 1, open3d's core.nns KD-tree (nanoflann's L2 adaptor) over the float32 points:
 *   ((0 + dx^2) + dy^2) + dz^2 in float, then sqrt in double as outliers.py takes it.
 *
 * Built at first use by core/native.py (-O2 -std=c99: in ISO C mode gcc does not contract
 * a * b + c into a fused multiply-add, and every sum below is one addition per statement, so
 * each rounds as the reference's does). The neighbour *set* is the reference's whenever the k-th
 * distance is not tied with a point left out; where it is (the reference keeps whichever of the
 * tied points its tree meets first), the row is flagged, and a caller that needs the indices
 * asks the reference for that row.
 *
 * The search: the points bucketed into a grid of cubic cells (a counting sort, O(n)); each query
 * visits the cells ring by ring (Chebyshev rings around its own cell), skips cells that cannot
 * hold a point nearer than its k-th so far, and stops once the k-th is nearer than anything
 * outside the rings visited. Both bounds keep a relative margin of 1e-5 and an absolute one of
 * 1e-7 m, far above the rounding of a float32 distance (~1e-7 relative): a point skipped is
 * farther than the k-th, so it is neither a neighbour nor a tie.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

typedef int64_t ts_i;

#define TS_MARGIN_REL 1e-5
#define TS_MARGIN_ABS 1e-7

static double ts_d2_f64(const float *q, const float *p)
{
    double dx = (double)q[0] - (double)p[0];
    double dy = (double)q[1] - (double)p[1];
    double dz = (double)q[2] - (double)p[2];
    double s = 0.0;
    s += dx * dx;
    s += dy * dy;
    s += dz * dz;
    return s;
}

static double ts_d2_f32(const float *q, const float *p)
{
    float dx = q[0] - p[0];
    float dy = q[1] - p[1];
    float dz = q[2] - p[2];
    float s = 0.0f;
    s += dx * dx;
    s += dy * dy;
    s += dz * dz;
    return (double)s;
}

/* floor(t) for a finite t well inside the int64 range, without the libm call */
static ts_i ts_floor(double t)
{
    ts_i c = (ts_i)t;
    return (t < (double)c) ? c - 1 : c;
}

/* Gap [m] from coordinate x to the interval [lo, lo + h], less the absolute margin (<= 0: none). */
static double ts_gap(double x, double lo, double h)
{
    double g = 0.0;
    if (x < lo) {
        g = lo - x;
    } else if (x > lo + h) {
        g = x - (lo + h);
    }
    return g - TS_MARGIN_ABS;
}

/* The k nearest of the n points P (n x 3 float32) to each of the m queries Q (m x 3 float32),
 * k <= n: squared distances by `metric` (0 or 1, see the top), sorted ascending, written as their
 * square roots to out_d (m x k, double) with the point indices to out_i (m x k); out_tie[q] is 1
 * where the k-th distance is tied with a point left out. `cell_m` the grid's cell edge [m] (made
 * coarser when the points' box would need more than 4 n + 4096 cells). Returns 0, -1 when out of
 * memory, -2 for bad arguments. */
int ts_knn(const float *P, ts_i n, const float *Q, ts_i m, ts_i k, int metric, double cell_m, double *out_d,
           ts_i *out_i, unsigned char *out_tie)
{
    double lo[3], hi[3], h = cell_m;
    ts_i dim[3], ncell;
    ts_i *start = NULL, *order = NULL, *cid = NULL, *fill = NULL, *bi = NULL;
    double *bd = NULL;
    double (*d2)(const float *, const float *) = metric == 0 ? ts_d2_f64 : ts_d2_f32;
    int rc = -1;

    if (n < 1 || k < 1 || k > n || m < 0 || !(h > 0.0) || (metric != 0 && metric != 1)) {
        return -2;
    }
    for (int a = 0; a < 3; a++) {
        lo[a] = INFINITY;
        hi[a] = -INFINITY;
    }
    for (ts_i j = 0; j < n; j++) {
        for (int a = 0; a < 3; a++) {
            double v = (double)P[3 * j + a];
            if (v < lo[a]) lo[a] = v;
            if (v > hi[a]) hi[a] = v;
        }
    }
    for (;;) {
        double total = 1.0;
        for (int a = 0; a < 3; a++) {
            dim[a] = ts_floor((hi[a] - lo[a]) / h) + 1;
            total *= (double)dim[a];
        }
        if (total <= 4.0 * (double)n + 4096.0) break;
        h *= 1.5;
    }
    ncell = dim[0] * dim[1] * dim[2];
    start = (ts_i *)calloc((size_t)ncell + 1, sizeof(ts_i));
    fill = (ts_i *)malloc((size_t)ncell * sizeof(ts_i));
    order = (ts_i *)malloc((size_t)n * sizeof(ts_i));
    cid = (ts_i *)malloc((size_t)n * sizeof(ts_i));
    bd = (double *)malloc((size_t)k * sizeof(double));
    bi = (ts_i *)malloc((size_t)k * sizeof(ts_i));
    if (!start || !fill || !order || !cid || !bd || !bi) goto done;

    for (ts_i j = 0; j < n; j++) { /* the cell of each point, clamped against rounding */
        ts_i c[3];
        for (int a = 0; a < 3; a++) {
            c[a] = ts_floor(((double)P[3 * j + a] - lo[a]) / h);
            if (c[a] < 0) c[a] = 0;
            if (c[a] >= dim[a]) c[a] = dim[a] - 1;
        }
        cid[j] = (c[0] * dim[1] + c[1]) * dim[2] + c[2];
        start[cid[j] + 1]++;
    }
    for (ts_i c = 0; c < ncell; c++) start[c + 1] += start[c];
    memcpy(fill, start, (size_t)ncell * sizeof(ts_i));
    for (ts_i j = 0; j < n; j++) order[fill[cid[j]]++] = j;

    for (ts_i qi = 0; qi < m; qi++) {
        const float *q = Q + 3 * qi;
        double qd[3], tie = INFINITY;
        ts_i c[3], r0 = 0, r1 = 0, cnt = 0;
        for (int a = 0; a < 3; a++) {
            ts_i below, above;
            qd[a] = (double)q[a];
            c[a] = ts_floor((qd[a] - lo[a]) / h);
            below = c[a] < 0 ? -c[a] : (c[a] >= dim[a] ? c[a] - (dim[a] - 1) : 0);
            if (below > r0) r0 = below; /* the first ring that meets the grid */
            below = c[a] < 0 ? -c[a] : c[a];
            above = dim[a] - 1 - c[a];
            if (above < 0) above = -above;
            if (below > r1) r1 = below; /* the last ring that meets the grid */
            if (above > r1) r1 = above;
        }
        for (ts_i r = r0; r <= r1; r++) {
            /* the ring's cells that lie in the grid (a query beyond it costs no empty cells) */
            ts_i i0 = c[0] - r < 0 ? 0 : c[0] - r, i1 = c[0] + r >= dim[0] ? dim[0] - 1 : c[0] + r;
            ts_i j0 = c[1] - r < 0 ? 0 : c[1] - r, j1 = c[1] + r >= dim[1] ? dim[1] - 1 : c[1] + r;
            ts_i l0 = c[2] - r < 0 ? 0 : c[2] - r, l1 = c[2] + r >= dim[2] ? dim[2] - 1 : c[2] + r;
            for (ts_i i = i0; i <= i1; i++) {
                ts_i di = i < c[0] ? c[0] - i : i - c[0];
                for (ts_i j = j0; j <= j1; j++) {
                    ts_i dj = j < c[1] ? c[1] - j : j - c[1];
                    int shell = di < r && dj < r; /* inside the ring's shell in x and y: its two z faces */
                    ts_i first = shell ? c[2] - r : l0, last = shell ? c[2] + r : l1;
                    ts_i step = shell ? 2 * r : 1;
                    for (ts_i l = first; l <= last; l += step) {
                        ts_i id;
                        if (l < 0 || l >= dim[2]) continue;
                        id = (i * dim[1] + j) * dim[2] + l;
                        if (start[id] == start[id + 1]) continue;
                        if (cnt == k) { /* skip a cell that cannot hold a point as near as the k-th */
                            double g2 = 0.0, g;
                            g = ts_gap(qd[0], lo[0] + (double)i * h, h);
                            if (g > 0.0) g2 += g * g;
                            g = ts_gap(qd[1], lo[1] + (double)j * h, h);
                            if (g > 0.0) g2 += g * g;
                            g = ts_gap(qd[2], lo[2] + (double)l * h, h);
                            if (g > 0.0) g2 += g * g;
                            if (g2 * (1.0 - TS_MARGIN_REL) > bd[k - 1]) continue;
                        }
                        for (ts_i t = start[id]; t < start[id + 1]; t++) {
                            ts_i p = order[t], s;
                            double d = d2(q, P + 3 * p);
                            if (cnt < k) {
                                s = cnt++;
                            } else if (d < bd[k - 1]) {
                                if (bd[k - 1] < tie) tie = bd[k - 1]; /* the k-th so far leaves */
                                s = k - 1;
                            } else {
                                if (d < tie) tie = d;
                                continue;
                            }
                            while (s > 0 && bd[s - 1] > d) {
                                bd[s] = bd[s - 1];
                                bi[s] = bi[s - 1];
                                s--;
                            }
                            bd[s] = d;
                            bi[s] = p;
                        }
                    }
                }
            }
            if (cnt == k) { /* done when nothing outside the rings visited can be as near */
                double bound = INFINITY;
                for (int a = 0; a < 3; a++) {
                    double b;
                    if (c[a] - r > 0) { /* cells below the rings on this axis */
                        b = qd[a] - (lo[a] + (double)(c[a] - r) * h);
                        if (b < bound) bound = b;
                    }
                    if (c[a] + r < dim[a] - 1) { /* and above */
                        b = lo[a] + (double)(c[a] + r + 1) * h - qd[a];
                        if (b < bound) bound = b;
                    }
                }
                bound -= TS_MARGIN_ABS;
                if (bound > 0.0 && bd[k - 1] < bound * bound * (1.0 - TS_MARGIN_REL)) break;
            }
        }
        for (ts_i s = 0; s < k; s++) {
            out_d[qi * k + s] = sqrt(bd[s]);
            out_i[qi * k + s] = bi[s];
        }
        out_tie[qi] = tie == bd[k - 1] ? 1 : 0;
    }
    rc = 0;
done:
    free(start);
    free(fill);
    free(order);
    free(cid);
    free(bd);
    free(bi);
    return rc;
}
