/* Analytic Jacobian of the rendered image, one work-item per listed (face) pixel.
 *
 * Column layout (ncol = 14 + K + L, then the residual as column ncol):
 *   0..6 pose, 7..13 light, 14..14+K-1 shape, 14+K.. texture.
 * Output J is column-major: J[col * stride + slot * C + c] for the pixel's slot in pix[] and
 * channel c, so each column is contiguous for the reduction (gram) and the host never reads
 * it unless the full Jacobian is asked for.
 *
 * The triangle and self-shadow flag of a pixel are held fixed (the visibility buffer of the
 * render; the shadow test is repeated here with the same shadow map); the surface point moves with the triangle's vertices: its barycentrics depend on
 * the projected vertices (dlambda from the edge functions, then the perspective correction),
 * so every geometric derivative includes the image-space motion term
 * (texture gradient, normal and position change through dbeta).
 * deriv (N, G, 8), G = 7 + K: per vertex and geometric parameter [dY(3), dq(2), dn(3)].
 */
__kernel void jacobian(__global const int *pix, int npix, int width,
                       __global const int *tri_id, __global const float *smap, int ssize,
                       __constant float *sm, int use_shadow,
                       __global const int *tris, __global const float *q, __global const float *Y,
                       __global const float *nrm, __global const float *uv,
                       __global const float *deriv, int G,
                       __global const float *tex, __global const float *tex_modes, int L_modes,
                       int tw, int th, int C, __constant float *lp, __constant float *dlp, int weak,
                       __global const float *target, __global float *J, int stride)
{
    int slot = get_global_id(0);
    if (slot >= npix) return;
    int o = pix[slot];
    float2 p = (float2)(o % width + 0.5f, o / width + 0.5f);
    int t = tri_id[o];
    int vi[3] = {tris[3 * t], tris[3 * t + 1], tris[3 * t + 2]};
    float2 qq[3], bb[3], uvk[3];
    float3 Yk[3], nk[3];
    float zk[3];
    for (int k = 0; k < 3; ++k) {
        qq[k] = load2(q, vi[k]);
        bb[k] = qq[k] - p;
        Yk[k] = load3(Y, vi[k]);
        nk[k] = load3(nrm, vi[k]);
        uvk[k] = load2(uv, vi[k]);
        zk[k] = Yk[k].z;
    }
    float3 lam = screen_bary(p, qq[0], qq[1], qq[2]);
    float E[3] = {cross2(bb[1], bb[2]), cross2(bb[2], bb[0]), cross2(bb[0], bb[1])};
    float A = E[0] + E[1] + E[2];
    float lm[3] = {lam.x, lam.y, lam.z};
    float depth;
    float3 beta3 = persp_bary(lam, (float3)(zk[0], zk[1], zk[2]), weak, &depth);
    float be[3] = {beta3.x, beta3.y, beta3.z};
    float3 P = be[0] * Yk[0] + be[1] * Yk[1] + be[2] * Yk[2];
    float3 n = be[0] * nk[0] + be[1] * nk[1] + be[2] * nk[2];
    float inv_n = 1.0f / length(n);
    float3 N = n * inv_n;
    float2 s = be[0] * uvk[0] + be[1] * uvk[1] + be[2] * uvk[2];
    float inv_p = 1.0f / length(P);
    float3 V = weak ? (float3)(0.0f, 0.0f, -1.0f) : -P * inv_p;
    float3 L = (float3)(lp[0], lp[1], lp[2]);
    int lit = use_shadow ? shadow_lit(smap, ssize, sm, P, dot(N, L)) : 1;
    float inv_A = 1.0f / A, inv_z[3] = {1.0f / zk[0], 1.0f / zk[1], 1.0f / zk[2]};
    float w[3], W = 0.0f;
    for (int k = 0; k < 3; ++k) { w[k] = lm[k] * inv_z[k]; W += w[k]; }
    float inv_W = 1.0f / W;
    float kd = lp[4], ks = lp[5], alpha = lp[6];

    float nl = dot(N, L);
    float3 Rv = 2.0f * nl * N - L;
    float rv = dot(Rv, V);
    int front = nl > 0.0f, shiny = front && rv > 0.0f;
    float diff = front ? nl : 0.0f;
    float spec = shiny ? pow(rv, alpha) : 0.0f;
    float dspec_drv = shiny ? alpha * pow(rv, alpha - 1.0f) : 0.0f;
    float direct = lit ? kd * diff + ks * spec : 0.0f;
    float T[MAXC], Tu[MAXC], Tv[MAXC], l[MAXC], col[MAXC];
    tex_bilinear(tex, tw, th, C, s, T, Tu, Tv);
    for (int c = 0; c < C; ++c) { col[c] = lp[7 + c]; l[c] = lp[3] + col[c] * direct; }

    int K = G - 7, ncol = 14 + K + L_modes;
    for (int c = 0; c < C; ++c)
        J[ncol * stride + slot * C + c] = l[c] * T[c] - target[o * C + c];

    /* geometric parameters: pose (columns 0..6) and shape (columns 14..) */
    for (int g = 0; g < G; ++g) {
        float3 dY[3], dn[3];
        float2 db[3];
        float dz[3];
        for (int k = 0; k < 3; ++k) {
            __global const float *d = deriv + ((long)vi[k] * G + g) * 8;
            dY[k] = (float3)(d[0], d[1], d[2]);
            db[k] = (float2)(d[3], d[4]);
            dn[k] = (float3)(d[5], d[6], d[7]);
            dz[k] = d[2];
        }
        float dE[3] = {cross2(db[1], bb[2]) + cross2(bb[1], db[2]),
                       cross2(db[2], bb[0]) + cross2(bb[2], db[0]),
                       cross2(db[0], bb[1]) + cross2(bb[0], db[1])};
        float dA = dE[0] + dE[1] + dE[2];
        float dbe[3];
        if (weak) {
            for (int k = 0; k < 3; ++k) dbe[k] = (dE[k] - lm[k] * dA) * inv_A;
        } else {
            float dw[3], dW = 0.0f;
            for (int k = 0; k < 3; ++k) {
                dw[k] = ((dE[k] - lm[k] * dA) * inv_A - w[k] * dz[k]) * inv_z[k];
                dW += dw[k];
            }
            for (int k = 0; k < 3; ++k) dbe[k] = (dw[k] - be[k] * dW) * inv_W;
        }
        float3 dP = (float3)(0.0f), dnn = (float3)(0.0f);
        float2 ds = (float2)(0.0f);
        for (int k = 0; k < 3; ++k) {
            dP += dbe[k] * Yk[k] + be[k] * dY[k];
            dnn += dbe[k] * nk[k] + be[k] * dn[k];
            ds += dbe[k] * uvk[k];
        }
        float3 dN = (dnn - N * dot(N, dnn)) * inv_n;
        float3 dV = weak ? (float3)(0.0f) : (V * dot(V, dP) - dP) * inv_p;
        float dnl = dot(dN, L);
        float drv = dot(2.0f * dnl * N + 2.0f * nl * dN, V) + dot(Rv, dV);
        float ddirect = lit ? kd * (front ? dnl : 0.0f) + ks * dspec_drv * drv : 0.0f;
        int colm = g < 7 ? g : 14 + (g - 7);
        for (int c = 0; c < C; ++c)
            J[colm * stride + slot * C + c] = col[c] * ddirect * T[c] + l[c] * (Tu[c] * ds.x + Tv[c] * ds.y);
    }

    /* light parameters (columns 7..13); dlp = [dL/daz (3), dL/del (3), dcol/dbalance (3)] */
    for (int a = 0; a < 2; ++a) {
        float3 dL = (float3)(dlp[3 * a], dlp[3 * a + 1], dlp[3 * a + 2]);
        float dnl = dot(N, dL);
        float drv = dot(2.0f * dnl * N - dL, V);
        float ddirect = lit ? kd * (front ? dnl : 0.0f) + ks * dspec_drv * drv : 0.0f;
        for (int c = 0; c < C; ++c) J[(7 + a) * stride + slot * C + c] = col[c] * ddirect * T[c];
    }
    float lnrv = shiny ? log(rv) : 0.0f;
    for (int c = 0; c < C; ++c) {
        int r = slot * C + c;
        J[9 * stride + r] = T[c];
        J[10 * stride + r] = lit ? col[c] * diff * T[c] : 0.0f;
        J[11 * stride + r] = lit ? col[c] * spec * T[c] : 0.0f;
        J[12 * stride + r] = lit ? col[c] * ks * spec * lnrv * T[c] : 0.0f;
        J[13 * stride + r] = dlp[6 + c] * direct * T[c];
    }

    /* texture coefficients (columns 14+K..): linear */
    for (int m = 0; m < L_modes; ++m) {
        float Tm[MAXC], mu[MAXC], mv[MAXC];
        tex_bilinear(tex_modes + (long)m * tw * th * C, tw, th, C, s, Tm, mu, mv);
        for (int c = 0; c < C; ++c) J[(14 + K + m) * stride + slot * C + c] = l[c] * Tm[c];
    }
}
