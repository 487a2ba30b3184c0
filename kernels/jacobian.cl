/* Analytic Jacobian of the rendered image, one work-item per listed (face) pixel.
 *
 * Column layout (ncol = 14 + K + L, then the residual as column ncol):
 *   0..6 pose, 7..13 light, 14..14+K-1 shape, 14+K.. texture.
 * Output J uses a panel layout: row r = slot * C + c (pixel slot in pix[], channel c) of
 * column col is at JIDX(r, col) = ((r / ROWBLOCK) * nc + col) * ROWBLOCK + r % ROWBLOCK,
 * nc = ncol + 1: column-major inside panels of ROWBLOCK rows, so a work-group's stores stay
 * within a few pages (plain column-major stores, 480 kB apart, made this kernel 2x slower on
 * PoCL) and the reduction still reads contiguous column segments. The host never reads J
 * unless the full Jacobian is asked for.
 *
 * The triangle and self-shadow flag of a pixel are held fixed (the render's visibility
 * buffer; the shadow test is repeated here on the same shadow map). The surface point moves
 * with the triangle's vertices: its barycentrics depend on the projected vertices (dlambda
 * from the edge functions, then the perspective correction), so every geometric derivative
 * includes the image-space motion term (texture gradient, normal and position change
 * through dbeta). The residual column is this kernel's own rendering (same formulas as
 * shade.cl, built with -cl-fast-relaxed-math: equal to ~1e-6) minus the target.
 * deriv (N, G, 8), G = 7 + K: per vertex and geometric parameter [dY(3), dq(2), dn(3)].
 */
#define JIDX(r, col) ((((r) / ROWBLOCK) * nc + (col)) * ROWBLOCK + (r) % ROWBLOCK)

__kernel void jacobian(__global const int *pix, int npix, int width,
                       __global const int *tri_id, __global const float *smap, int ssize,
                       __constant float *sm, int use_shadow,
                       __global const int *tris, __global const float *q, __global const float *Y,
                       __global const float *nrm, __global const float *uv,
                       __global const float *deriv, int G,
                       __global const float *tex, __global const float *tex_modes, int L_modes,
                       int tw, int th, int C, __constant float *lp, __constant float *dlp, int weak,
                       __global const float *target, __global float *J, int nc)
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
    float inv_n = 1.0f / len3(n);
    float3 N = n * inv_n;
    float2 s = be[0] * uvk[0] + be[1] * uvk[1] + be[2] * uvk[2];
    float inv_p = 1.0f / len3(P);
    float3 V = weak ? (float3)(0.0f, 0.0f, -1.0f) : -P * inv_p;
    float3 L = (float3)(lp[0], lp[1], lp[2]);
    int lit = use_shadow ? shadow_lit(smap, ssize, sm, P, dot3(N, L)) : 1;
    float inv_A = 1.0f / A, inv_z[3] = {1.0f / zk[0], 1.0f / zk[1], 1.0f / zk[2]};
    float w[3], W = 0.0f;
    for (int k = 0; k < 3; ++k) { w[k] = lm[k] * inv_z[k]; W += w[k]; }
    float inv_W = 1.0f / W;
    float kd = lp[4], ks = lp[5], alpha = lp[6];

    float nl = dot3(N, L);
    float3 Rv = 2.0f * nl * N - L;
    float rv = dot3(Rv, V);
    int front = nl > 0.0f, shiny = front && rv > 0.0f;
    float diff = front ? nl : 0.0f;
    float lnrv = shiny ? log(rv) : 0.0f;
    float spec = shiny ? exp(alpha * lnrv) : 0.0f;            /* pow() is ~2x slower on PoCL */
    float dspec_drv = shiny ? alpha * spec / rv : 0.0f;
    float direct = lit ? kd * diff + ks * spec : 0.0f;
    float T[MAXC], Tu[MAXC], Tv[MAXC], l[MAXC], col[MAXC];
    tex_bilinear(tex, tw, th, C, s, T, Tu, Tv);
    for (int c = 0; c < C; ++c) { col[c] = lp[7 + c]; l[c] = lp[3] + col[c] * direct; }

    int K = G - 7, ncol = 14 + K + L_modes;
    for (int c = 0; c < C; ++c)
        J[JIDX(slot * C + c, ncol)] = l[c] * T[c] - target[o * C + c];

    /* Geometric parameters (pose: columns 0..6, shape: columns 14..). Every geometric
     * derivative of I_c is linear in the triangle's vertex derivatives (dY_k, dq_k, dn_k), so
     * per pixel we fold the chain once into weights and per parameter take dot products:
     *   d direct = dn . a' + dP . b'   with  dN = (dn - N (N.dn)) / |n|,  dV = (V (V.dP) - dP) / |P|,
     *     a = lit (kd [N.L > 0] L + ks spec' (2 (N.V) L + 2 (N.L) V)),  b = lit ks spec' R,
     *     a' = (a - N (N.a)) / |n|,  b' = (V (V.b) - b) / |P|  (b' = 0 in weak perspective);
     *   dI_c = sum_k dbeta_k h_ck + col_c T_c sum_k beta_k (dn_k . a' + dY_k . b'),
     *     h_ck = col_c T_c (n_k . a' + Y_k . b') + l_c (dT_c/ds . uv_k);
     * and sum_k dbeta_k h_ck is pulled back (reverse mode) through the perspective correction
     * and the edge functions to weights on dq_k (2) and dz_k. */
    float3 a = lit ? kd * (front ? 1.0f : 0.0f) * L
                     + ks * dspec_drv * (2.0f * dot3(N, V) * L + 2.0f * nl * V) : (float3)(0.0f);
    float3 bvec = lit ? ks * dspec_drv * Rv : (float3)(0.0f);
    float3 a1 = (a - N * dot3(N, a)) * inv_n;
    float3 b1 = weak ? (float3)(0.0f) : (V * dot3(V, bvec) - bvec) * inv_p;
    float3 an[3], bY[3];
    float2 wq[MAXC][3];
    float wz[MAXC][3], ct[MAXC];
    for (int k = 0; k < 3; ++k) { an[k] = be[k] * a1; bY[k] = be[k] * b1; }
    float2 pp[3];
    for (int k = 0; k < 3; ++k) pp[k] = (float2)(bb[k].y, -bb[k].x);    /* cross2(d, b_k) = d . pp[k] */
    for (int c = 0; c < C; ++c) {
        ct[c] = col[c] * T[c];
        float h[3], g[3], gl[3], ge[3], hb = 0.0f, gll = 0.0f;
        for (int k = 0; k < 3; ++k) {
            h[k] = ct[c] * (dot3(nk[k], a1) + dot3(Yk[k], b1)) + l[c] * (Tu[c] * uvk[k].x + Tv[c] * uvk[k].y);
            hb += h[k] * be[k];
        }
        for (int k = 0; k < 3; ++k) {
            g[k] = weak ? h[k] : (h[k] - hb) * inv_W;           /* d/d w_k (pinhole) or d/d lambda_k */
            gl[k] = weak ? g[k] : g[k] * inv_z[k];              /* d/d lambda_k */
            wz[c][k] = weak ? 0.0f : -g[k] * w[k] * inv_z[k];   /* d/d z_k */
            gll += gl[k] * lm[k];
        }
        for (int k = 0; k < 3; ++k) ge[k] = (gl[k] - gll) * inv_A;    /* d/d E_k */
        /* E_0 = cross2(b1,b2), E_1 = cross2(b2,b0), E_2 = cross2(b0,b1) */
        wq[c][0] = ge[2] * pp[1] - ge[1] * pp[2];
        wq[c][1] = ge[0] * pp[2] - ge[2] * pp[0];
        wq[c][2] = ge[1] * pp[0] - ge[0] * pp[1];
    }
    /* all of it as one 8-vector of weights per channel and corner, matching deriv's
     * [dY(3), dq(2), dn(3)] entries: dI_c/dp_g = sum_k Wt[c][k] . deriv[v_k, g, :] */
    float8 Wt[MAXC][3];
    for (int c = 0; c < C; ++c)
        for (int k = 0; k < 3; ++k)
            Wt[c][k] = (float8)(ct[c] * bY[k].x, ct[c] * bY[k].y, ct[c] * bY[k].z + wz[c][k],
                               wq[c][k].x, wq[c][k].y, ct[c] * an[k].x, ct[c] * an[k].y, ct[c] * an[k].z);
    for (int g = 0; g < G; ++g) {
        float8 d0 = vload8(0, deriv + ((long)vi[0] * G + g) * 8);
        float8 d1 = vload8(0, deriv + ((long)vi[1] * G + g) * 8);
        float8 d2 = vload8(0, deriv + ((long)vi[2] * G + g) * 8);
        int colm = g < 7 ? g : 14 + (g - 7);
        for (int c = 0; c < C; ++c) {
            float8 acc = Wt[c][0] * d0 + Wt[c][1] * d1 + Wt[c][2] * d2;
            float4 h4 = acc.lo + acc.hi;
            float2 h2 = h4.lo + h4.hi;
            J[JIDX(slot * C + c, colm)] = h2.x + h2.y;
        }
    }

    /* light parameters (columns 7..13); dlp = [dL/daz (3), dL/del (3), dcol/dbalance (3)] */
    for (int a = 0; a < 2; ++a) {
        float3 dL = (float3)(dlp[3 * a], dlp[3 * a + 1], dlp[3 * a + 2]);
        float dnl = dot3(N, dL);
        float drv = dot3(2.0f * dnl * N - dL, V);
        float ddirect = lit ? kd * (front ? dnl : 0.0f) + ks * dspec_drv * drv : 0.0f;
        for (int c = 0; c < C; ++c) J[JIDX(slot * C + c, 7 + a)] = col[c] * ddirect * T[c];
    }
    for (int c = 0; c < C; ++c) {
        int r = slot * C + c;
        J[JIDX(r, 9)] = T[c];
        J[JIDX(r, 10)] = lit ? col[c] * diff * T[c] : 0.0f;
        J[JIDX(r, 11)] = lit ? col[c] * spec * T[c] : 0.0f;
        J[JIDX(r, 12)] = lit ? col[c] * ks * spec * lnrv * T[c] : 0.0f;
        J[JIDX(r, 13)] = dlp[6 + c] * direct * T[c];
    }

    /* texture coefficients (columns 14+K..): linear */
    for (int m = 0; m < L_modes; ++m) {
        float Tm[MAXC], mu[MAXC], mv[MAXC];
        tex_bilinear(tex_modes + (long)m * tw * th * C, tw, th, C, s, Tm, mu, mv);
        for (int c = 0; c < C; ++c) J[JIDX(slot * C + c, 14 + K + m)] = l[c] * Tm[c];
    }
}
