/* Reductions for Gauss-Newton (built with -cl-fast-relaxed-math so the inner loop vectorizes). */

/* Partial Gram matrices of J in the panel layout of jacobian.cl (nc columns, residual last:
 * gives J^T r and r^T r). Work-item g sums the panels [g*chunk, (g+1)*chunk) of the upper
 * triangle: partial[g * npairs + k], k running over (a, b >= a) row by row. Blocks of 4 x 4
 * columns (a, b) share each load (8 loads per 16 products; 1 x 4 blocks were ~1.5x slower);
 * columns past nc - 1 are clamped to the last one and dropped. The rows: jacobian.cl's, of npix[0]
 * listed pixels in 8-pixel blocks of `channels` x 8 rows (work-items past them write zeros). */
__kernel void gram(__global const float *J, int nc, __global const int *npix, int channels, int chunk,
                   __global float *partial)
{
    int g = get_global_id(0), nrows = (npix[0] + 7) / 8 * 8 * channels;
    int p0 = g * chunk, p1 = min(p0 + chunk, (nrows + ROWBLOCK - 1) / ROWBLOCK);
    int npairs = nc * (nc + 1) / 2;
    __global float *out = partial + (long)g * npairs;
    for (int a = 0; a < nc; a += 4) {
        for (int b = a; b < nc; b += 4) {
            float acc[4][4] = {{0.0f}};
            for (int p = p0; p < p1; ++p) {
                __global const float *base = J + (long)p * nc * ROWBLOCK;
                __global const float *ja[4], *jb[4];
                for (int u = 0; u < 4; ++u) {
                    ja[u] = base + min(a + u, nc - 1) * ROWBLOCK;
                    jb[u] = base + min(b + u, nc - 1) * ROWBLOCK;
                }
                int n = min(ROWBLOCK, nrows - p * ROWBLOCK);
                for (int i = 0; i < n; ++i) {
                    float x0 = ja[0][i], x1 = ja[1][i], x2 = ja[2][i], x3 = ja[3][i];
                    float y0 = jb[0][i], y1 = jb[1][i], y2 = jb[2][i], y3 = jb[3][i];
                    acc[0][0] += x0 * y0; acc[0][1] += x0 * y1; acc[0][2] += x0 * y2; acc[0][3] += x0 * y3;
                    acc[1][0] += x1 * y0; acc[1][1] += x1 * y1; acc[1][2] += x1 * y2; acc[1][3] += x1 * y3;
                    acc[2][0] += x2 * y0; acc[2][1] += x2 * y1; acc[2][2] += x2 * y2; acc[2][3] += x2 * y3;
                    acc[3][0] += x3 * y0; acc[3][1] += x3 * y1; acc[3][2] += x3 * y2; acc[3][3] += x3 * y3;
                }
            }
            for (int u = 0; u < 4 && a + u < nc; ++u)
                for (int v = 0; v < 4 && b + v < nc; ++v) {
                    int r = a + u, s = b + v;
                    if (s >= r) out[r * nc - r * (r - 1) / 2 + (s - r)] = acc[u][v];
                }
        }
    }
}

/* Partial sums of rows of 8 * width8 floats (jacobian.cl's fused per-work-item Gram matrices, one
 * row per 8-pixel block of the npix[0] listed pixels): work-item (g, e) adds float8 e of rows
 * [g*chunk, (g+1)*chunk) of P into out[g * width8 + e] (zero past the rows). */
__kernel void rowsum(__global const float8 *P, __global const int *npix, int width8, int chunk, __global float8 *out)
{
    int g = get_global_id(0), e = get_global_id(1), nrows = (npix[0] + 7) / 8;
    int r0 = g * chunk, r1 = min(r0 + chunk, nrows);
    float8 acc = 0.0f;
    for (int r = r0; r < r1; ++r) acc += P[(long)r * width8 + e];
    out[g * width8 + e] = acc;
}
