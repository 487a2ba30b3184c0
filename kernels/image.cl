/* Image kernels: Gaussian pyramid and colour bands. Images are (H, W, C) float, row-major. */

inline float px_clamped(__global const float *im, int w, int h, int C, int i, int j, int c)
{
    i = clamp(i, 0, h - 1);
    j = clamp(j, 0, w - 1);
    return im[(i * w + j) * C + c];
}

/* 5x5 binomial blur ([1 4 6 4 1]/16 separable, sigma = 1 px), clamp to edge. */
__kernel void blur5(__global const float *im, int w, int h, int C, __global float *out)
{
    const float k[5] = {1.0f / 16, 4.0f / 16, 6.0f / 16, 4.0f / 16, 1.0f / 16};
    int j = get_global_id(0), i = get_global_id(1);
    if (j >= w || i >= h) return;
    for (int c = 0; c < C; ++c) {
        float acc = 0.0f;
        for (int a = 0; a < 5; ++a)
            for (int b = 0; b < 5; ++b)
                acc += k[a] * k[b] * px_clamped(im, w, h, C, i + a - 2, j + b - 2, c);
        out[(i * w + j) * C + c] = acc;
    }
}

/* Blur + downsample by 2: [1 3 3 1]/8 separable over input pixels 2i-1..2i+2, so the output
 * pixel centre (i + 0.5) * 2 coincides with the filter centre; clamp to edge. */
__kernel void pyr_down(__global const float *im, int w, int h, int C, __global float *out, int ow, int oh)
{
    const float k[4] = {1.0f / 8, 3.0f / 8, 3.0f / 8, 1.0f / 8};
    int j = get_global_id(0), i = get_global_id(1);
    if (j >= ow || i >= oh) return;
    for (int c = 0; c < C; ++c) {
        float acc = 0.0f;
        for (int a = 0; a < 4; ++a)
            for (int b = 0; b < 4; ++b)
                acc += k[a] * k[b] * px_clamped(im, w, h, C, 2 * i + a - 1, 2 * j + b - 1, c);
        out[(i * ow + j) * C + c] = acc;
    }
}

/* Colour bands of an RGB image (H*W*3) -> (H*W*7): I = (R+G+B)/3, R, G, B, H (hue in [0,1)),
 * S = (max-min)/max (0 where max = 0), V = max. */
__kernel void bands(__global const float *im, __global float *out)
{
    int o = get_global_id(0);
    float r = im[3 * o], g = im[3 * o + 1], b = im[3 * o + 2];
    float mx = max(r, max(g, b)), mn = min(r, min(g, b)), d = mx - mn;
    float hue = 0.0f;
    if (d > 0.0f) {
        if (mx == r) hue = (g - b) / d;
        else if (mx == g) hue = 2.0f + (b - r) / d;
        else hue = 4.0f + (r - g) / d;
        hue /= 6.0f;
        if (hue < 0.0f) hue += 1.0f;
    }
    __global float *y = out + 7 * o;
    y[0] = (r + g + b) / 3.0f; y[1] = r; y[2] = g; y[3] = b;
    y[4] = hue; y[5] = mx > 0.0f ? d / mx : 0.0f; y[6] = mx;
}
