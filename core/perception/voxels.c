/* The voxel store's neighbourhood gather, compiled (core/perception/voxels.py, VoxelStore.support):
 * the same slots in the same order as the numpy walk of that method, which stays the reference
 * and the fallback. Built at first use by core/native.py.
 *
 * Each block keeps its voxels in a linked list (head per block, next per voxel, -1 ends it). The
 * walk goes level by level: the first voxel of every block in the order given, then the second
 * of every block that has one, and so on; each voxel gives its alive slots in ring order
 * (voxel id * cap + 0 .. cap - 1).
 */
#include <stdint.h>

typedef int64_t ts_i;

/* heads: nh voxel ids (>= 0), overwritten (the walk's work array); v_next: per voxel, the next
 * voxel of its block or -1; alive: per slot, 1 where it holds a point; cap: slots per voxel.
 * Writes the alive slots to out (room for every alive slot of the store) and returns their count. */
ts_i ts_support(ts_i *heads, ts_i nh, const ts_i *v_next, const unsigned char *alive, ts_i cap, ts_i *out)
{
    ts_i n = 0;
    while (nh > 0) {
        ts_i kept = 0;
        for (ts_i i = 0; i < nh; i++) {
            ts_i v = heads[i], nxt;
            const unsigned char *a = alive + v * cap;
            for (ts_i j = 0; j < cap; j++) {
                if (a[j]) out[n++] = v * cap + j;
            }
            nxt = v_next[v];
            if (nxt >= 0) heads[kept++] = nxt;
        }
        nh = kept;
    }
    return n;
}
