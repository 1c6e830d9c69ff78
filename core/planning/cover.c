/* ---- tiltscan: the occupancy grid's coverage counts (core/planning/occupancy.py), compiled.
   Every occupied cell covers the cells of its ball (the inflation) and of its near shell; per
   padded cell two counts say by how many occupied cells it is covered, so that a cell that empties
   uncovers exactly its own ball and shell, whatever else lies around. A cell's class is the
   highest of its empty class (the floor and ceiling bands; the pad is blocked), NEAR when a shell
   covers it and BLOCKED when a ball does (0 free, 1 near, 2 blocked). The numpy fallback in
   occupancy.py computes the same counts and classes. ---- */
#include <stdint.h>

typedef int64_t ts_i;

static unsigned char ts_class(const uint16_t *ball_count, const uint16_t *near_count, const unsigned char *empty,
                              ts_i i) {
  unsigned char c = empty[i];
  if (ball_count[i]) return 2;
  if (near_count[i] && c < 1) return 1;
  return c;
}

/* base: n padded flat indices of cells that became occupied (sign +1) or emptied (sign -1);
   ball (nb) and near (nn): the flat offsets of a cell's ball and of its shell. Counts and classes
   are updated in place; the caller removes only cells it added, so no count goes below zero. */
void ts_cover(const ts_i *base, ts_i n, const ts_i *ball, ts_i nb, const ts_i *near, ts_i nn,
              uint16_t *ball_count, uint16_t *near_count, unsigned char *cls, const unsigned char *empty, int sign) {
  ts_i j, k, i;
  if (sign > 0) {
    for (j = 0; j < n; ++j) {
      const ts_i b = base[j];
      for (k = 0; k < nb; ++k) {
        i = b + ball[k];
        ball_count[i] += 1;
        cls[i] = 2;
      }
      for (k = 0; k < nn; ++k) {
        i = b + near[k];
        near_count[i] += 1;
        if (cls[i] < 1) cls[i] = 1;
      }
    }
    return;
  }
  for (j = 0; j < n; ++j) {
    const ts_i b = base[j];
    for (k = 0; k < nb; ++k) {
      i = b + ball[k];
      ball_count[i] -= 1;
      cls[i] = ts_class(ball_count, near_count, empty, i);
    }
    for (k = 0; k < nn; ++k) {
      i = b + near[k];
      near_count[i] -= 1;
      cls[i] = ts_class(ball_count, near_count, empty, i);
    }
  }
}
