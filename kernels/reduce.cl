/* Reductions for Gauss-Newton (built with -cl-fast-relaxed-math so the inner loop vectorizes). */

/* Partial Gram matrices of J in the panel layout of jacobian.cl (nc columns, residual last:
 * gives J^T r and r^T r). Work-item g sums the panels [g*chunk, (g+1)*chunk) of the upper
 * triangle: partial[g * npairs + k], k running over (a, b >= a) row by row. */
__kernel void gram(__global const float *J, int nc, int nrows, int chunk, __global float *partial)
{
    int g = get_global_id(0);
    int p0 = g * chunk, p1 = min(p0 + chunk, (nrows + ROWBLOCK - 1) / ROWBLOCK);
    int npairs = nc * (nc + 1) / 2, k = 0;
    for (int a = 0; a < nc; ++a)
        for (int b = a; b < nc; ++b) {
            float acc = 0.0f;
            for (int p = p0; p < p1; ++p) {
                __global const float *ja = J + ((long)p * nc + a) * ROWBLOCK;
                __global const float *jb = J + ((long)p * nc + b) * ROWBLOCK;
                int n = min(ROWBLOCK, nrows - p * ROWBLOCK);
                for (int i = 0; i < n; ++i) acc += ja[i] * jb[i];
            }
            partial[(long)g * npairs + k++] = acc;
        }
}
