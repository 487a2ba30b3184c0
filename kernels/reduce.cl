/* Reductions for Gauss-Newton (built with -cl-fast-relaxed-math so the row loop vectorizes). */

/* Partial Gram matrices: work-item g sums rows [g*chunk, (g+1)*chunk) of the upper triangle
 * of J^T J for the ncol columns of J (residual last: gives J^T r and r^T r). */
__kernel void gram(__global const float *J, int ncol, int nrows, int stride, int chunk,
                   __global float *partial)
{
    int g = get_global_id(0);
    int r0 = g * chunk, r1 = min(r0 + chunk, nrows);
    int npairs = ncol * (ncol + 1) / 2, k = 0;
    for (int a = 0; a < ncol; ++a) {
        __global const float *ja = J + (long)a * stride;
        for (int b = a; b < ncol; ++b) {
            __global const float *jb = J + (long)b * stride;
            float acc = 0.0f;
            for (int r = r0; r < r1; ++r) acc += ja[r] * jb[r];
            partial[(long)g * npairs + k++] = acc;
        }
    }
}
