/* Rasterization to a visibility buffer (exact z-buffer, top-left-equivalent fill rule).
 * One work-item per pixel loops over its TILE x TILE tile's triangle list (binned on the host).
 * Coverage uses fixed-point (1/256 px) vertex positions and exact 64-bit edge functions set
 * up per triangle on the host (geometry.edge_setup, with the tie rule baked in: a pixel
 * centre on an edge belongs to the side given by a symbolic perturbation p + (-eps, eps^2),
 * so shared edges and vertices are covered exactly once). Barycentrics and depth use the
 * float positions; ties in depth go to the lower triangle id. */

__kernel void rasterize(__global const long *edges, __global const float *q, __global const float *z,
                        __global const int *tris, __global const int *tile_start,
                        __global const int *tile_tris, int width, int height, int tiles_x, int weak,
                        __global int *tri_id, __global float *depth, __global float *bary)
{
    int j = get_global_id(0), i = get_global_id(1);
    if (j >= width || i >= height) return;
    long px = ((long)j << 8) + 128, py = ((long)i << 8) + 128;
    float2 pf = (float2)(j + 0.5f, i + 0.5f);
    int tile = (i / TILE) * tiles_x + j / TILE;
    float best = INFINITY;
    int best_t = -1;
    float3 best_b = (float3)(0.0f);
    for (int k = tile_start[tile]; k < tile_start[tile + 1]; ++k) {
        int t = tile_tris[k];
        __global const long *e = edges + 9 * t;
        if (e[0] * px + e[1] * py + e[2] <= 0 || e[3] * px + e[4] * py + e[5] <= 0 ||
            e[6] * px + e[7] * py + e[8] <= 0)
            continue;
        int v0 = tris[3 * t], v1 = tris[3 * t + 1], v2 = tris[3 * t + 2];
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
