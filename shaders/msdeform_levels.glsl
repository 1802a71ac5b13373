// Whether an H×W level of the deformable attention fits in `rest` tokens, with
// no H·W that overflows and no division (this runs per invocation and level):
// once H and W are at most rest and their float product is, the true H·W is
// within a few ulp of rest, far below 2^31, so the int product that decides is
// exact. 65536·65536 wraps to 0 in an int.
bool level_fits(int h, int w, int rest) {
  return h > 0 && w > 0 && h <= rest && w <= rest && float(h) * float(w) <= float(rest) && h * w <= rest;
}
