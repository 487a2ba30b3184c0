/* Reductions for Gauss-Newton (built with -cl-fast-relaxed-math so the inner loop vectorizes). */

/* Partial Gram matrices of J in the panel layout of jacobian.cl (nc columns, residual last:
 * gives J^T r and r^T r). Work-item g sums the panels [g*chunk, (g+1)*chunk) of the upper
 * triangle: partial[g * npairs + k], k running over (a, b >= a) row by row. Four columns b
 * share each load of column a. */
__kernel void gram(__global const float *J, int nc, int nrows, int chunk, __global float *partial)
{
    int g = get_global_id(0);
    int p0 = g * chunk, p1 = min(p0 + chunk, (nrows + ROWBLOCK - 1) / ROWBLOCK);
    int npairs = nc * (nc + 1) / 2;
    __global float *out = partial + (long)g * npairs;
    int row_start = 0;                       /* index of pair (a, a) */
    for (int a = 0; a < nc; ++a) {
        for (int b = a; b < nc; b += 4) {
            int nb = min(4, nc - b);
            float acc0 = 0.0f, acc1 = 0.0f, acc2 = 0.0f, acc3 = 0.0f;
            for (int p = p0; p < p1; ++p) {
                __global const float *base = J + (long)p * nc * ROWBLOCK;
                __global const float *ja = base + a * ROWBLOCK;
                __global const float *j0 = base + b * ROWBLOCK;
                /* columns past nc - 1 are clamped to the last one and dropped below */
                __global const float *j1 = base + min(b + 1, nc - 1) * ROWBLOCK;
                __global const float *j2 = base + min(b + 2, nc - 1) * ROWBLOCK;
                __global const float *j3 = base + min(b + 3, nc - 1) * ROWBLOCK;
                int n = min(ROWBLOCK, nrows - p * ROWBLOCK);
                for (int i = 0; i < n; ++i) {
                    float x = ja[i];
                    acc0 += x * j0[i];
                    acc1 += x * j1[i];
                    acc2 += x * j2[i];
                    acc3 += x * j3[i];
                }
            }
            int k = row_start + (b - a);
            out[k] = acc0;
            if (nb > 1) out[k + 1] = acc1;
            if (nb > 2) out[k + 2] = acc2;
            if (nb > 3) out[k + 3] = acc3;
        }
        row_start += nc - a;
    }
}
