/* The Embree scene's rays and hits, compiled (sim/raycast.py, EmbreeScene with native=True): the
 * same RayHits, bit for bit, as the numpy path of that module, which stays the reference and the
 * fallback. Built at first use by core/native.py with -O2 -std=c99 (no fused multiply-add, no
 * fast-math). Two passes around open3d's cast_rays instead of about fifteen numpy ones:
 *
 *   ts_embree_rays  the (n, 6) float32 rays [origin, direction] of one origin, as numpy's cast;
 *   ts_embree_hits  open3d's answer -> body id, fraction of the range, normal facing the origin.
 *
 * The normal is turned where np.einsum("ij,ij->i", normal, direction) > 0: einsum sums the three
 * products of a row as (x0 * y0 + x2 * y2) + x1 * y1, and so does this (the sign of a sum near 0
 * depends on the order).
 */
#include <stdint.h>

/* rays (n x 6 float32) = [origin, directions[i]], each float64 rounded to float32 as numpy casts */
void ts_embree_rays(int64_t n, const double *origin, const double *directions, float *rays)
{
    const float ox = (float)origin[0], oy = (float)origin[1], oz = (float)origin[2];
    for (int64_t i = 0; i < n; i++) {
        float *r = rays + 6 * i;
        const double *d = directions + 3 * i;
        r[0] = ox;
        r[1] = oy;
        r[2] = oz;
        r[3] = (float)d[0];
        r[4] = (float)d[1];
        r[5] = (float)d[2];
    }
}

/* EmbreeScene.cast after cast_rays: t_hit (float32), geometry and primitive ids (uint32) of n
 * rays; a ray misses unless t_hit <= range_m in float32 (inf, NaN and hits beyond the range miss). Tables:
 * first_triangle (n_geometries + 1 entries: each geometry's first triangle, then the count),
 * normals ((count + 1) x 3 float64, the last row zeros: no hit), body_of_geometry (n_geometries +
 * 1 entries, the last -1). Writes body (int64), fraction (t_hit / range_m, 1.0 on a miss) and
 * normal (n x 3, facing the ray's origin; zeros on a miss). Returns 0, or -1 when a hit names a
 * geometry or triangle outside the tables. */
int64_t ts_embree_hits(int64_t n, const float *t_hit, const uint32_t *geometry_ids, const uint32_t *primitive_ids,
                       double range_m, int64_t n_geometries, const int64_t *first_triangle, const double *normals,
                       const int64_t *body_of_geometry, const double *directions, int64_t *body, double *fraction,
                       double *normal)
{
    const int64_t count = first_triangle[n_geometries];
    const float range_f = (float)range_m; /* numpy compares a float32 array with a Python float in float32 */
    for (int64_t i = 0; i < n; i++) {
        const float t = t_hit[i];
        const double *d = directions + 3 * i;
        double *out = normal + 3 * i;
        if (!(t <= range_f)) {
            body[i] = body_of_geometry[n_geometries];
            fraction[i] = 1.0;
            out[0] = normals[3 * count];
            out[1] = normals[3 * count + 1];
            out[2] = normals[3 * count + 2];
            continue;
        }
        const int64_t g = (int64_t)geometry_ids[i];
        if (g >= n_geometries) {
            return -1;
        }
        const int64_t tri = first_triangle[g] + (int64_t)primitive_ids[i];
        if (tri >= first_triangle[g + 1]) {
            return -1;
        }
        const double *nrm = normals + 3 * tri;
        const double p0 = nrm[0] * d[0];
        const double p1 = nrm[1] * d[1];
        const double p2 = nrm[2] * d[2];
        double dot = p0 + p2;
        dot = dot + p1;
        if (dot > 0.0) {
            out[0] = -nrm[0];
            out[1] = -nrm[1];
            out[2] = -nrm[2];
        } else {
            out[0] = nrm[0];
            out[1] = nrm[1];
            out[2] = nrm[2];
        }
        double f = (double)t;
        f = f / range_m;
        fraction[i] = f;
        body[i] = body_of_geometry[g];
    }
    return 0;
}
