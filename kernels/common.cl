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

/* select(a, b, m) for lane masks m (-1 / 0, from comparisons) written as ?:, which compiles
 * to an inline blend: PoCL calls its vector select() builtin out of line. */
#define SELECT(a, b, m) ((m) ? (b) : (a))

/* 8-pixel (float8 lane) helpers of the vectorized kernels (shade.cl, jacobian.cl):
 * per-lane gathers a[i.s0], ..., a[i.s7] of a float / int buffer. */
#define G8(a, i) ((float8)(a[(i).s0], a[(i).s1], a[(i).s2], a[(i).s3], a[(i).s4], a[(i).s5], a[(i).s6], a[(i).s7]))
#define GI8(a, i) ((int8)(a[(i).s0], a[(i).s1], a[(i).s2], a[(i).s3], a[(i).s4], a[(i).s5], a[(i).s6], a[(i).s7]))

/* Bilinear lookup set-up of tex_bilinear for 8 coordinates (su, sv): element offsets i00
 * (texel x0, y0) and i01 (row y0 + 1) of a (th, tw, C) texture, fractions fx, fy, and
 * inx, iny = 1 where the lookup is not clamped in x / y (else 0; the gradient is 0 there). */
typedef struct { int8 i00, i01; float8 fx, fy, inx, iny; } Bilinear8;

inline Bilinear8 bilinear8(float8 su, float8 sv, int tw, int th, int C)
{
    Bilinear8 b;
    float8 x = su * tw - 0.5f, y = (1.0f - sv) * th - 0.5f;
    b.inx = SELECT((float8)0.0f, (float8)1.0f, x >= 0.0f & x <= tw - 1.0f);
    b.iny = SELECT((float8)0.0f, (float8)1.0f, y >= 0.0f & y <= th - 1.0f);
    x = clamp(x, 0.0f, tw - 1.0f);
    y = clamp(y, 0.0f, th - 1.0f);
    int8 x0 = min(convert_int8(floor(x)), tw - 2), y0 = min(convert_int8(floor(y)), th - 2);
    b.fx = x - convert_float8(x0);
    b.fy = y - convert_float8(y0);
    b.i00 = (y0 * tw + x0) * C;
    b.i01 = b.i00 + tw * C;
    return b;
}

/* Self-shadow test of 8 camera-frame points P against the orthographic light-view depth
 * map. sm = [M (9, rows), offset (3), scale, cx, cy, texel_mm]; ndotl = N.L; returns a lane
 * mask (-1 where lit, 0 where shadowed); points outside the map are lit. */
inline int8 shadow_lit8(__global const float *smap, int ssize, __constant float *sm,
                        float8 Px, float8 Py, float8 Pz, float8 ndotl)
{
    float8 plx = sm[0] * Px + sm[1] * Py + sm[2] * Pz + sm[9];
    float8 ply = sm[3] * Px + sm[4] * Py + sm[5] * Pz + sm[10];
    float8 plz = sm[6] * Px + sm[7] * Py + sm[8] * Pz + sm[11];
    int8 jj = convert_int8(floor(sm[12] * plx + sm[13])), ii = convert_int8(floor(sm[12] * ply + sm[14]));
    int8 off = jj < 0 | ii < 0 | jj >= ssize | ii >= ssize;
    float8 c = clamp(ndotl, 0.1f, 1.0f);
    float8 slope = min(sqrt(1.0f - c * c) / c, 8.0f);
    float8 bias = sm[15] * (1.5f + 2.0f * slope);
    float8 sd = G8(smap, SELECT(ii * ssize + jj, (int8)0, off));
    return off | (plz <= sd + bias);
}
