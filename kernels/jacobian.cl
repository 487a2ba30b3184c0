/* Analytic Jacobian of the rendered image, one work-item per 8 listed (face) pixels, as
 * float8 lanes (built per channel count, -DCHANNELS; the per-pixel float3 version ran scalar
 * in PoCL and took ~2x as long, see facepipe/bench/render.py).
 *
 * Column layout (ncol = 14 + K + L, then the residual as column ncol):
 *   0..6 pose, 7..13 light, 14..14+K-1 shape, 14+K.. texture.
 * G = 0 computes no geometric column (no pose, no shape; deriv and vrow are not read): the
 * layout is then light 0..6, texture 7.., residual at ncol = 7 + L (a light or texture step).
 * NL = 0 computes no light column (a pose, shape or texture step): the columns after the
 * light's move down by 7 (pose 0..6, shape 7..; in general pose (7 if G > 0), light (NL),
 * shape (K), texture (L), residual).
 * pix: the listed pixels (kernels/compact.cl), npix_buf[0] of them (the launch covers an upper
 * bound: work-items past them return).
 * Rows: the pixel block b = slot / 8 (slot: index in pix[]) has rows JROW(b, c) + lane for
 * channel c and lane = slot % 8, so one block's channel is 8 consecutive rows (one vstore8);
 * rows of lanes past npix are 0. Output J uses a panel layout: row r of column col is at
 * JIDX(r, col) = ((r / ROWBLOCK) * nc + col) * ROWBLOCK + r % ROWBLOCK, nc = ncol + 1:
 * column-major inside panels of ROWBLOCK rows (a multiple of 8), so a work-group's stores
 * stay within a few pages (plain column-major stores, 480 kB apart, made the kernel 2x slower
 * on PoCL) and the reduction still reads contiguous column segments. The host never reads J
 * unless the full Jacobian is asked for.
 * fused = 1 (geometric columns only, NL = 0, no texture, and a free slot in the derivative
 * rows: G = 7 (the pose alone, 8 wide) or G <= 15 (pose and up to 8 shape modes, 16 wide);
 * the fit's pose and identity steps) writes no J: each work-item sums its rows' Gram matrix
 * in private memory, the row being the G derivatives with the residual in the last slot of
 * the row (W = 8 or 16; the table's zero padding), and stores the W x W sum [J r]^T [J r]
 * to P[blk * W * W ..] (reduce.cl's rowsum adds them up).
 *
 * The triangle and self-shadow flag of a pixel are held fixed (the render's visibility
 * buffer; the shadow test is repeated here on the same shadow map). The pixel is evaluated
 * with common.cl's shading (surface8, shadow_lit8, phong8, bilinear8_grad, shaded8) on the
 * rasterizer's barycentrics (bary), as shade.cl does, so the residual column is the rendered
 * image minus the target bit for bit. The surface point moves with the triangle's vertices:
 * its barycentrics depend on the projected vertices (dlambda from the edge functions, then
 * the perspective correction), so every geometric derivative includes the image-space
 * motion term (texture gradient, normal and position change through dbeta).
 * deriv (R, 8, GP), G = 7 + K, GP = G rounded up to 16 (8 when G <= 8): per vertex (row vrow[v] for vertex v,
 * only the vertices of the listed pixels' triangles have one) the entries [dY(3), dq(2), dn(3)]
 * of each geometric parameter (7 pose, then K shape; zero past G).
 */
#define JIDX(r, col) ((((r) / ROWBLOCK) * nc + (col)) * ROWBLOCK + (r) % ROWBLOCK)
#define JROW(b, c) (((b) * CHANNELS + (c)) * 8)
/* store the 8 lanes of column col, channel c (0 in lanes past npix) */
#define STORE(col, c, v) (J8[JIDX(JROW(blk, c), (col)) / 8] = SELECT((float8)0.0f, (v), valid))
/* corner k's part of lane ln's derivatives (VT: float8 or float16 over the parameters), from
 * its derivative-table row d, entry e at d[e * stride]: the shared dY/dn part into cm, each
 * channel's depth and texture-coordinate part into acc[c] (the weights Bw, Wr: see below) */
#define ADD_CORNER(VT, d, stride) do { \
        VT d2 = (d)[2 * (stride)], d3 = (d)[3 * (stride)], d4 = (d)[4 * (stride)]; \
        cm += Bw[k][0][ln] * (d)[0] + Bw[k][1][ln] * (d)[stride] + Bw[k][2][ln] * d2 \
            + Bw[k][3][ln] * (d)[5 * (stride)] + Bw[k][4][ln] * (d)[6 * (stride)] + Bw[k][5][ln] * (d)[7 * (stride)]; \
        for (int c = 0; c < CHANNELS; ++c) \
            acc[c] += Wr[c][k][0][ln] * d2 + Wr[c][k][1][ln] * d3 + Wr[c][k][2][ln] * d4; \
    } while (0)
/* fused: lane ln's rows [derivatives, residual in the last slot LAST of the W-wide VT] added
 * to the W x W Gram sum gsum (W rows of VT) */
#define ADD_GRAM(VT, W, LAST, gsum) do { \
        for (int c = 0; c < CHANNELS; ++c) { \
            VT av = acc[c]; \
            av.LAST = res[c][ln]; \
            const float *a = (const float *)&av; \
            for (int g = 0; g < (W); ++g) (gsum)[g] += a[g] * av; \
        } \
    } while (0)

__kernel void jacobian(__global const int *pix, __global const int *npix_buf, int width,
                       __global const int *tri_id, __global const float *bary,
                       __global const float *smap, int ssize, __constant float *sm, int use_shadow,
                       __global const int *tris, __global const float *q, __global const float *Y,
                       __global const float *nrm, __global const float *uv,
                       __global const int *vrow, __global const float16 *deriv, int G,
                       __global const float *tex, __global const float *tex_modes, int L_modes,
                       int tw, int th, __constant float *lp, __constant float *dlp, int weak, int NL,
                       __global const float *target, __global float *J, int nc, int fused,
                       __global float *P)
{
    int blk = get_global_id(0), s0 = 8 * blk, npix = npix_buf[0];
    __global float8 *J8 = (__global float8 *)J;     /* vload8/vstore8 are out-of-line calls in PoCL */
    if (s0 >= npix) return;
    int8 slot = s0 + (int8)(0, 1, 2, 3, 4, 5, 6, 7);
    int8 valid = slot < npix;
    int8 o = GI8(pix, min(slot, npix - 1));
    float8 px = convert_float8(o % width) + 0.5f, py = convert_float8(o / width) + 0.5f;
    int8 t = GI8(tri_id, o);
    int8 vk[3] = {GI8(tris, 3 * t), GI8(tris, 3 * t + 1), GI8(tris, 3 * t + 2)};
    /* the pixel as shade.cl renders it */
    Surface8 s = surface8(bary, o, vk, Y, nrm, uv, weak, lp);
    int8 lit = use_shadow ? shadow_lit8(smap, ssize, sm, s.Px, s.Py, s.Pz, s.nl) : (int8)(-1);
    Phong8 f = phong8(s, lp, lit);
    Bilinear8 tb = bilinear8(s.su, s.sv, tw, th, CHANNELS);
    float8 T[CHANNELS], Tu[CHANNELS], Tv[CHANNELS], I[CHANNELS], l[CHANNELS];
    float col[CHANNELS];
    for (int c = 0; c < CHANNELS; ++c) {
        T[c] = bilinear8_grad(tex, tb, tw, th, CHANNELS, c, &Tu[c], &Tv[c]);
        I[c] = shaded8(lp, c, f.direct, T[c]);
        col[c] = lp[LP_COLOUR + c];
        l[c] = lp[LP_AMBIENT] + col[c] * f.direct;
    }

    /* the corners, for the derivatives */
    float8 be[3] = {s.b0, s.b1, s.b2}, bx[3], by[3], Yx[3], Yy[3], Yz[3], nx[3], ny[3], nz[3], su[3], sv[3];
    for (int k = 0; k < 3; ++k) {
        bx[k] = G8(q, 2 * vk[k]) - px;
        by[k] = G8(q, 2 * vk[k] + 1) - py;
        Yx[k] = G8(Y, 3 * vk[k]); Yy[k] = G8(Y, 3 * vk[k] + 1); Yz[k] = G8(Y, 3 * vk[k] + 2);
        nx[k] = G8(nrm, 3 * vk[k]); ny[k] = G8(nrm, 3 * vk[k] + 1); nz[k] = G8(nrm, 3 * vk[k] + 2);
        su[k] = G8(uv, 2 * vk[k]); sv[k] = G8(uv, 2 * vk[k] + 1);
    }
    /* barycentrics as functions of the projected corners, for the chain rule (the values
     * equal the rasterizer's be[] up to rounding): screen-space lambda_k = E_k / A with
     * E_0 = cross2(b1, b2), E_1 = cross2(b2, b0), E_2 = cross2(b0, b1), A = sum E_k; pinhole:
     * w_k = lambda_k / z_k, be_k = w_k / W, W = sum w_k */
    float8 E[3];
    for (int k = 0; k < 3; ++k) {
        int k1 = (k + 1) % 3, k2 = (k + 2) % 3;
        E[k] = bx[k1] * by[k2] - by[k1] * bx[k2];
    }
    float8 inv_A = 1.0f / (E[0] + E[1] + E[2]);
    float8 lm[3], inv_z[3], w[3];
    for (int k = 0; k < 3; ++k) { lm[k] = E[k] * inv_A; inv_z[k] = 1.0f / Yz[k]; w[k] = lm[k] * inv_z[k]; }
    float8 inv_W = 1.0f / (w[0] + w[1] + w[2]);

    float Lx = lp[LP_L], Ly = lp[LP_L + 1], Lz = lp[LP_L + 2], kd = lp[LP_DIFFUSE], ks = lp[LP_SPECULAR];
    float alpha = lp[LP_SHININESS];
    float8 Nx = s.Nx, Ny = s.Ny, Nz = s.Nz, Vx = s.Vx, Vy = s.Vy, Vz = s.Vz, nl = s.nl;
    float8 inv_n = s.inv_n, inv_p = s.inv_p;
    float8 Rx = 2.0f * nl * Nx - Lx, Ry = 2.0f * nl * Ny - Ly, Rz = 2.0f * nl * Nz - Lz;
    float8 spec = f.spec, diff = f.diff, direct = f.direct;
    float8 lnrv = f.log2rv * M_LN2_F;
    float8 dspec_drv = SELECT((float8)0.0f, alpha * spec / f.rv, f.shiny);

    int K = G > 0 ? G - 7 : 0, lo = G > 0 ? 7 : 0;        /* lo: the light's first column */
    int ncol = lo + NL + K + L_modes;
    float8 res[CHANNELS];
    for (int c = 0; c < CHANNELS; ++c) {
        res[c] = SELECT((float8)0.0f, I[c] - G8(target, o * CHANNELS + c), valid);
        if (!fused) STORE(ncol, c, res[c]);
    }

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
    float8 sl = SELECT((float8)0.0f, (float8)1.0f, lit), fr = SELECT((float8)0.0f, (float8)1.0f, f.front);
    float8 NV = Nx * Vx + Ny * Vy + Nz * Vz, sp = ks * dspec_drv;
    if (G > 0) {
        float8 ax = sl * (kd * fr * Lx + sp * (2.0f * NV * Lx + 2.0f * nl * Vx));
        float8 ay = sl * (kd * fr * Ly + sp * (2.0f * NV * Ly + 2.0f * nl * Vy));
        float8 az = sl * (kd * fr * Lz + sp * (2.0f * NV * Lz + 2.0f * nl * Vz));
        float8 bvx = sl * sp * Rx, bvy = sl * sp * Ry, bvz = sl * sp * Rz;
        float8 Na = Nx * ax + Ny * ay + Nz * az;
        float8 a1x = (ax - Nx * Na) * inv_n, a1y = (ay - Ny * Na) * inv_n, a1z = (az - Nz * Na) * inv_n;
        float8 Vb = Vx * bvx + Vy * bvy + Vz * bvz;
        float8 b1x = weak ? (float8)0.0f : (Vx * Vb - bvx) * inv_p;
        float8 b1y = weak ? (float8)0.0f : (Vy * Vb - bvy) * inv_p;
        float8 b1z = weak ? (float8)0.0f : (Vz * Vb - bvz) * inv_p;
        float8 na[3];
        for (int k = 0; k < 3; ++k)
            na[k] = nx[k] * a1x + ny[k] * a1y + nz[k] * a1z + Yx[k] * b1x + Yy[k] * b1y + Yz[k] * b1z;
        float8 vm = SELECT((float8)0.0f, (float8)1.0f, valid);
        /* per channel, corner and entry of deriv's [dY(3), dq(2), dn(3)] the weight (lanes):
         * dI_c/dp_g = sum_k sum_e Wt[c][k][e] deriv[v_k, e, g], where the dY and dn weights are
         * one channel factor ct_c times a shared one (Wt[c][k][e] = ct_c Bw[k][e'] for dY_x,
         * dY_y, dn; dY_z adds the channel's depth weight wz): so
         *   dI_c/dp_g = ct_c sum_k (Bw[k] . [dY, dn]_k,g) + sum_k (Wr[c][k] . [dY_z, dq]_k,g),
         * 6 + 3 C instead of 8 C products per corner and parameter. */
        float8 Bw[3][6], Wr[CHANNELS][3][3], ctv[CHANNELS];
        for (int k = 0; k < 3; ++k) {
            Bw[k][0] = be[k] * b1x; Bw[k][1] = be[k] * b1y; Bw[k][2] = be[k] * b1z;
            Bw[k][3] = be[k] * a1x; Bw[k][4] = be[k] * a1y; Bw[k][5] = be[k] * a1z;
        }
        for (int c = 0; c < CHANNELS; ++c) {
            float8 ct = col[c] * T[c] * vm, lc = l[c] * vm;
            ctv[c] = ct;
            float8 h[3], g[3], gl[3], hb = 0.0f, gll = 0.0f;
            for (int k = 0; k < 3; ++k) {
                h[k] = ct * na[k] + lc * (Tu[c] * su[k] + Tv[c] * sv[k]);
                hb += h[k] * be[k];
            }
            float8 wz[3], ge[3];
            for (int k = 0; k < 3; ++k) {
                g[k] = weak ? h[k] : (h[k] - hb) * inv_W;           /* d/d w_k (pinhole) or d/d lambda_k */
                gl[k] = weak ? g[k] : g[k] * inv_z[k];              /* d/d lambda_k */
                wz[k] = weak ? (float8)0.0f : -g[k] * w[k] * inv_z[k];   /* d/d z_k */
                gll += gl[k] * lm[k];
            }
            for (int k = 0; k < 3; ++k) ge[k] = (gl[k] - gll) * inv_A;    /* d/d E_k */
            for (int k = 0; k < 3; ++k) {
                /* dE_k = cross2(db_k1, b_k2) + cross2(b_k1, db_k2), cross2(d, b) = d.x b.y - d.y b.x */
                int k1 = (k + 1) % 3, k2 = (k + 2) % 3;
                Wr[c][k][0] = wz[k];
                Wr[c][k][1] = ge[k2] * by[k1] - ge[k1] * by[k2];
                Wr[c][k][2] = ge[k1] * bx[k2] - ge[k2] * bx[k1];
            }
        }
        /* per lane, 16 parameters at a time: float16 over g, scalar weights (no horizontal sums);
         * G <= 8 (the pose alone): 8 at a time, float8 (deriv's rows are then 8 wide) */
        int nchunk = (G + 15) / 16;
        int8 dr[3] = {GI8(vrow, vk[0]), GI8(vrow, vk[1]), GI8(vrow, vk[2])};
        if (G <= 8) {
            __global const float8 *d8 = (__global const float8 *)deriv;
            float8 gs[8];
            for (int g = 0; g < 8; ++g) gs[g] = 0.0f;
            for (int ln = 0; ln < 8; ++ln) {
                float8 acc[CHANNELS], cm = 0.0f;
                for (int c = 0; c < CHANNELS; ++c) acc[c] = 0.0f;
                for (int k = 0; k < 3; ++k) {
                    __global const float8 *d = d8 + dr[k][ln] * 8;
                    ADD_CORNER(float8, d, 1);
                }
                for (int c = 0; c < CHANNELS; ++c) acc[c] += ctv[c][ln] * cm;
                if (fused) {
                    ADD_GRAM(float8, 8, s7, gs);
                    continue;
                }
                for (int c = 0; c < CHANNELS; ++c) {
                    float8 a8 = acc[c];
                    const float *a = (const float *)&a8;
                    __global float *jr = J + JIDX(JROW(blk, 0) + ln + 8 * c, 0);
                    for (int g = 0; g < G; ++g)
                        jr[(g < 7 ? g : NL + g) * ROWBLOCK] = a[g];
                }
            }
            if (fused) {
                __global float8 *P8 = (__global float8 *)P + 8 * blk;
                for (int g = 0; g < 8; ++g) P8[g] = gs[g];
                return;
            }
            nchunk = 0;
        }
        float16 gs16[16];
        for (int g = 0; g < 16 && fused && nchunk; ++g) gs16[g] = 0.0f;
        for (int ln = 0; ln < 8 && nchunk; ++ln) {
            int rl = JROW(blk, 0) + ln;
            for (int ch = 0; ch < nchunk; ++ch) {
                float16 acc[CHANNELS], cm = 0.0f;
                for (int c = 0; c < CHANNELS; ++c) acc[c] = 0.0f;
                for (int k = 0; k < 3; ++k) {
                    __global const float16 *d = deriv + (dr[k][ln] * 8) * nchunk + ch;
                    ADD_CORNER(float16, d, nchunk);
                }
                for (int c = 0; c < CHANNELS; ++c) acc[c] += ctv[c][ln] * cm;
                if (fused) {                                /* nchunk = 1, G <= 15 */
                    ADD_GRAM(float16, 16, sf, gs16);
                    continue;
                }
                int gn = min(16, G - 16 * ch);
                for (int c = 0; c < CHANNELS; ++c) {
                    float16 a16 = acc[c];
                    const float *a = (const float *)&a16;
                    __global float *jr = J + JIDX(rl + 8 * c, 0);
                    for (int i = 0; i < gn; ++i) {
                        int g = 16 * ch + i;
                        jr[(g < 7 ? g : NL + g) * ROWBLOCK] = a[i];
                    }
                }
            }
        }
        if (fused && nchunk) {
            __global float16 *P16 = (__global float16 *)P + 16 * blk;
            for (int g = 0; g < 16; ++g) P16[g] = gs16[g];
            return;
        }
    }   /* G > 0 */

    /* light parameters (columns lo..lo+6, when NL); dlp: dL/daz, dL/del, dcol/dbalance (DLP_*) */
    for (int a = 0; a < 2 && NL; ++a) {
        __constant float *dL = dlp + (a ? DLP_EL : DLP_AZ);
        float dLx = dL[0], dLy = dL[1], dLz = dL[2];
        float8 dnl = Nx * dLx + Ny * dLy + Nz * dLz;
        float8 drv = (2.0f * dnl * Nx - dLx) * Vx + (2.0f * dnl * Ny - dLy) * Vy + (2.0f * dnl * Nz - dLz) * Vz;
        float8 ddirect = sl * (kd * fr * dnl + sp * drv);
        for (int c = 0; c < CHANNELS; ++c) STORE(lo + a, c, col[c] * ddirect * T[c]);
    }
    for (int c = 0; c < CHANNELS && NL; ++c) {
        STORE(lo + 2, c, T[c]);
        STORE(lo + 3, c, sl * col[c] * diff * T[c]);
        STORE(lo + 4, c, sl * col[c] * spec * T[c]);
        STORE(lo + 5, c, sl * col[c] * ks * spec * lnrv * T[c]);
        STORE(lo + 6, c, dlp[DLP_COLOUR + c] * direct * T[c]);
    }

    /* texture coefficients (columns 14+K..): linear */
    for (int m = 0; m < L_modes; ++m) {
        __global const float *tm = tex_modes + (long)m * tw * th * CHANNELS;
        for (int c = 0; c < CHANNELS; ++c) {
            STORE(lo + NL + K + m, c, l[c] * bilinear8_value(tm, tb, CHANNELS, c));
        }
    }
}
