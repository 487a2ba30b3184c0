/* Shared helpers of the facepipe kernels (prepended to every other .cl file).
 * Arrays are flat float/int buffers (no float3 buffers: their 16-byte stride differs from NumPy).
 * Conventions: pixel (row i, col j) centre at (j + 0.5, i + 0.5); texture coordinates
 * s = (u, v) in [0,1], v up: texel (row r, col c) centre at ((c + 0.5)/Wt, 1 - (r + 0.5)/Ht).
 * Build options: -DTILE (rasterizer tile edge, = geometry.TILE).
 */
#define MAXC 3

inline float cross2(float2 a, float2 b) { return a.x * b.y - a.y * b.x; }

/* float3 helpers that are always inlined (PoCL's inliner remarks show its float3 dot()
 * builtin called out of line). */
inline float dot3(float3 a, float3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
inline float len3(float3 a) { return sqrt(dot3(a, a)); }
inline float3 unit3(float3 a) { return a * (1.0f / len3(a)); }

inline float3 load3(__global const float *a, int i) { return (float3)(a[3 * i], a[3 * i + 1], a[3 * i + 2]); }
inline float2 load2(__global const float *a, int i) { return (float2)(a[2 * i], a[2 * i + 1]); }

/* Screen-space barycentrics of pixel centre p in triangle (q0,q1,q2), from float positions:
 * lambda_i = E_i / A with E_0 = (q1-p) x (q2-p) and cyclic, A = sum E_i. */
inline float3 screen_bary(float2 p, float2 q0, float2 q1, float2 q2)
{
    float2 b0 = q0 - p, b1 = q1 - p, b2 = q2 - p;
    float3 e = (float3)(cross2(b1, b2), cross2(b2, b0), cross2(b0, b1));
    return e / (e.x + e.y + e.z);
}

/* Perspective-correct barycentrics (weak: unchanged) and depth of the surface point. */
inline float3 persp_bary(float3 lam, float3 z, int weak, float *depth)
{
    if (weak) { *depth = dot3(lam, z); return lam; }
    float3 w = lam / z;
    float s = w.x + w.y + w.z;
    *depth = 1.0f / s;
    return w / s;
}

/* Bilinear lookup (clamp to edge) of a (th, tw, C) texture at s; value[c] and the
 * gradient d value / d s (du[c], dv[c]); the gradient is 0 where the lookup is clamped. */
inline void tex_bilinear(__global const float *tex, int tw, int th, int C, float2 s,
                         float *val, float *du, float *dv)
{
    float x = s.x * tw - 0.5f, y = (1.0f - s.y) * th - 0.5f;
    float inx = (x >= 0.0f && x <= tw - 1.0f) ? 1.0f : 0.0f;
    float iny = (y >= 0.0f && y <= th - 1.0f) ? 1.0f : 0.0f;
    x = clamp(x, 0.0f, tw - 1.0f);
    y = clamp(y, 0.0f, th - 1.0f);
    int x0 = min((int)floor(x), tw - 2), y0 = min((int)floor(y), th - 2);
    float fx = x - x0, fy = y - y0;
    int i00 = (y0 * tw + x0) * C, i01 = i00 + tw * C;
    for (int c = 0; c < C; ++c) {
        float t00 = tex[i00 + c], t10 = tex[i00 + C + c], t01 = tex[i01 + c], t11 = tex[i01 + C + c];
        float a = t00 + fx * (t10 - t00), b = t01 + fx * (t11 - t01);
        val[c] = a + fy * (b - a);
        du[c] = inx * ((1.0f - fy) * (t10 - t00) + fy * (t11 - t01)) * tw;
        dv[c] = -iny * ((1.0f - fx) * (t01 - t00) + fx * (t11 - t10)) * th;
    }
}

/* Self-shadow test of camera-frame point P against the orthographic light-view depth map.
 * sm = [M (9, rows), offset (3), scale, cx, cy, texel_mm]; returns 1 when lit. */
inline int shadow_lit(__global const float *smap, int ssize, __constant float *sm, float3 P, float ndotl)
{
    float3 pl = (float3)(sm[0] * P.x + sm[1] * P.y + sm[2] * P.z + sm[9],
                         sm[3] * P.x + sm[4] * P.y + sm[5] * P.z + sm[10],
                         sm[6] * P.x + sm[7] * P.y + sm[8] * P.z + sm[11]);
    int jj = (int)floor(sm[12] * pl.x + sm[13]), ii = (int)floor(sm[12] * pl.y + sm[14]);
    if (jj < 0 || ii < 0 || jj >= ssize || ii >= ssize) return 1;
    float c = clamp(ndotl, 0.1f, 1.0f);
    float slope = min(sqrt(1.0f - c * c) / c, 8.0f);
    float bias = sm[15] * (1.5f + 2.0f * slope);
    return pl.z <= smap[ii * ssize + jj] + bias;
}
