/* Rasterization to a visibility buffer (exact z-buffer, top-left-equivalent fill rule).
 * One work-item per row of a TILE x TILE tile (TILE = 8) walks the tile's triangle list
 * (binned on the host) with the row's 8 pixels as one long8/float8 vector, so every
 * triangle's data is loaded once per 8 pixels and the tests run as SIMD (a per-pixel
 * work-item loop stays scalar in PoCL: its loop vectorizer does not see across the list
 * loop, and float2/float3 values block it; that version was 2x slower).
 * Coverage uses fixed-point (1/256 px) vertex positions and exact 64-bit edge functions set
 * up per triangle by edge_setup (with the tie rule baked in: a pixel centre on an edge
 * belongs to the side given by a symbolic perturbation p + (-eps, eps^2), so shared edges
 * and vertices are covered exactly once). Depth uses the float positions (screen-space
 * barycentrics from the edge functions, then the perspective correction: RASTER_DEPTH);
 * ties in depth go to the lower triangle id. The barycentrics of the front-most
 * triangle are computed once per pixel after the loop, and only when ``want_bary`` (the
 * shadow map needs depth only; tri_id and bary are then left unwritten). */
#if TILE != 8
#error "raster.cl works on 8-pixel tile rows (float8)"
#endif

/* Integer edge functions of triangle t for the exact coverage test, from fixed-point vertex
 * positions qfix (N,2) int (geometry.snap). With the corners ordered to positive area, edge
 * (a -> b) gives E(p) = A px + B py + C, A = -(by - ay), B = bx - ax,
 * C = (by - ay) ax - (bx - ax) ay + tie, p in fixed point; a pixel centre is covered when all
 * three E > 0. tie = 1 when (dy > 0 or (dy == 0 and dx > 0)), else 0, resolves E = 0 as the
 * perturbation above. A zero-area triangle gets E = 0 (covers nothing).
 * edges (M, 9) long [A0, B0, C0, A1, ...]; one work-item per triangle. */
__kernel void edge_setup(__global const int *qfix, __global const int *tris, int ntri, __global long *edges)
{
    int t = get_global_id(0);
    if (t >= ntri) return;
    long2 a = convert_long2(vload2(tris[3 * t], qfix)), b = convert_long2(vload2(tris[3 * t + 1], qfix));
    long2 c = convert_long2(vload2(tris[3 * t + 2], qfix));
    long area = (b.x - a.x) * (c.y - a.y) - (b.y - a.y) * (c.x - a.x);
    if (area < 0) { long2 tmp = b; b = c; c = tmp; }
    long2 p[3] = {a, b, c};
    __global long *e = edges + 9 * t;
    for (int k = 0; k < 3; ++k) {
        long2 u = p[k], v = p[(k + 1) % 3];
        long dx = v.x - u.x, dy = v.y - u.y;
        long tie = (dy > 0 || (dy == 0 && dx > 0)) ? 1 : 0;
        e[3 * k] = area ? -dy : 0;
        e[3 * k + 1] = area ? dx : 0;
        e[3 * k + 2] = area ? dy * u.x - dx * u.y + tie : 0;
    }
}

/* Depth of pixel centres (px[], py) in triangle (v0, v1, v2) and, through b0..b2, their
 * perspective-correct barycentrics; T is float or float8 (8 pixels of a row). */
#define RASTER_DEPTH(T, px, py, v0, v1, v2, b0, b1, b2, d)                                   \
    {                                                                                         \
        T x0 = q[2 * (v0)] - (px), x1 = q[2 * (v1)] - (px), x2 = q[2 * (v2)] - (px);         \
        float y0 = q[2 * (v0) + 1] - (py), y1 = q[2 * (v1) + 1] - (py), y2 = q[2 * (v2) + 1] - (py); \
        T e0 = x1 * y2 - y1 * x2, e1 = x2 * y0 - y2 * x0, e2 = x0 * y1 - y0 * x1;           \
        T se = e0 + e1 + e2;                                                                  \
        T l0 = e0 / se, l1 = e1 / se, l2 = e2 / se;                                           \
        float z0 = z[v0], z1 = z[v1], z2 = z[v2];                                             \
        if (weak) { b0 = l0; b1 = l1; b2 = l2; d = l0 * z0 + l1 * z1 + l2 * z2; }             \
        else {                                                                                \
            T w0 = l0 / z0, w1 = l1 / z1, w2 = l2 / z2;                                       \
            T sw = w0 + w1 + w2;                                                              \
            b0 = w0 / sw; b1 = w1 / sw; b2 = w2 / sw; d = 1.0f / sw;                          \
        }                                                                                     \
    }

__kernel void rasterize(__global const long *edges, __global const float *q, __global const float *z,
                        __global const int *tris, __global const int *tile_start,
                        __global const int *tile_tris, int width, int height, int tiles_x, int ntiles,
                        int weak, int want_bary, __global int *tri_id, __global float *depth,
                        __global float *bary)
{
    int g = get_global_id(0), tile = g / TILE;
    if (tile >= ntiles) return;
    int i = (tile / tiles_x) * TILE + g % TILE, j0 = (tile % tiles_x) * TILE;
    if (i >= height) return;
    const int8 lane = (int8)(0, 1, 2, 3, 4, 5, 6, 7);
    long8 px = convert_long8(((j0 + lane) << 8) + 128);
    long py = ((long)i << 8) + 128;
    float8 pfx = convert_float8(j0 + lane) + 0.5f;
    float pfy = i + 0.5f;
    float8 best = INFINITY, b0, b1, b2, d;
    int8 best_t = -1;
    for (int k = tile_start[tile]; k < tile_start[tile + 1]; ++k) {
        int t = tile_tris[k];
        __global const long *e = edges + 9 * t;
        long8 in = (e[0] * px + (e[1] * py + e[2]) > 0) & (e[3] * px + (e[4] * py + e[5]) > 0) &
                   (e[6] * px + (e[7] * py + e[8]) > 0);
        int v0 = tris[3 * t], v1 = tris[3 * t + 1], v2 = tris[3 * t + 2];
        RASTER_DEPTH(float8, pfx, pfy, v0, v1, v2, b0, b1, b2, d)
        int8 take = convert_int8(in) & ((d < best) | ((d == best) & (t < best_t)));
        best = select(best, d, take);
        best_t = select(best_t, (int8)t, take);
    }
    float dd[8];
    int tt[8];
    vstore8(best, 0, dd);
    vstore8(best_t, 0, tt);
    for (int l = 0; l < TILE && j0 + l < width; ++l) {
        int o = i * width + j0 + l, t = tt[l];
        depth[o] = dd[l];
        if (!want_bary) continue;
        tri_id[o] = t;
        float c0 = 0.0f, c1 = 0.0f, c2 = 0.0f, dl;
        if (t >= 0)
            RASTER_DEPTH(float, pfx[l], pfy, tris[3 * t], tris[3 * t + 1], tris[3 * t + 2], c0, c1, c2, dl)
        bary[3 * o] = c0; bary[3 * o + 1] = c1; bary[3 * o + 2] = c2;
    }
}
