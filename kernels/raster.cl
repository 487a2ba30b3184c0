/* Rasterization to a visibility buffer (exact z-buffer, top-left-equivalent fill rule).
 * One work-item per pixel loops over its TILE x TILE tile's triangle list (binned on the host).
 * Coverage uses fixed-point (1/256 px) vertex positions and 64-bit edge functions; a pixel
 * centre on an edge belongs to the side given by a symbolic perturbation p + (-eps, eps^2),
 * so shared edges and vertices are covered exactly once. Barycentrics and depth use the
 * float positions; ties in depth go to the lower triangle id. */

inline int covers(long2 a, long2 b, long2 p)
{
    long dx = b.x - a.x, dy = b.y - a.y;
    long e = dx * (p.y - a.y) - dy * (p.x - a.x);
    return e > 0 || (e == 0 && (dy > 0 || (dy == 0 && dx > 0)));
}

__kernel void rasterize(__global const int *qfix, __global const float *q, __global const float *z,
                        __global const int *tris, __global const int *tile_start,
                        __global const int *tile_tris, int width, int height, int tiles_x, int weak,
                        __global int *tri_id, __global float *depth, __global float *bary)
{
    int j = get_global_id(0), i = get_global_id(1);
    if (j >= width || i >= height) return;
    long2 p = (long2)(((long)j << 8) + 128, ((long)i << 8) + 128);
    float2 pf = (float2)(j + 0.5f, i + 0.5f);
    int tile = (i / TILE) * tiles_x + j / TILE;
    float best = INFINITY;
    int best_t = -1;
    float3 best_b = (float3)(0.0f);
    for (int k = tile_start[tile]; k < tile_start[tile + 1]; ++k) {
        int t = tile_tris[k];
        int v0 = tris[3 * t], v1 = tris[3 * t + 1], v2 = tris[3 * t + 2];
        long2 a = (long2)(qfix[2 * v0], qfix[2 * v0 + 1]);
        long2 b = (long2)(qfix[2 * v1], qfix[2 * v1 + 1]);
        long2 c = (long2)(qfix[2 * v2], qfix[2 * v2 + 1]);
        long area = (b.x - a.x) * (c.y - a.y) - (b.y - a.y) * (c.x - a.x);
        if (area == 0) continue;
        if (area < 0) { long2 tmp = b; b = c; c = tmp; }
        if (!covers(a, b, p) || !covers(b, c, p) || !covers(c, a, p)) continue;
        float3 lam = screen_bary(pf, load2(q, v0), load2(q, v1), load2(q, v2));
        float d;
        float3 beta = persp_bary(lam, (float3)(z[v0], z[v1], z[v2]), weak, &d);
        if (d < best || (d == best && t < best_t)) { best = d; best_t = t; best_b = beta; }
    }
    int o = i * width + j;
    tri_id[o] = best_t;
    depth[o] = best;
    bary[3 * o] = best_b.x; bary[3 * o + 1] = best_b.y; bary[3 * o + 2] = best_b.z;
}
