/* Per-vertex derivative table of the Jacobian (kernels/jacobian.cl's deriv input) on the
 * device: the twin of facepipe/render/geometry.py's vertex_derivatives (NumPy), so a
 * Jacobian no longer builds it on the host and uploads it (issue 11: at 8 shape modes the
 * host table cost about as much as the Jacobian kernel itself).
 *
 * One work-item per listed vertex v = rows[i] (nrows_buf[0] of them, kernels/compact.cl; the
 * launch covers an upper bound, in whole work-groups); it writes D[i] (8 entries x GP parameters,
 * zero past G = 7 + K): per geometric parameter g (7 pose, then K shape) the derivatives of
 * [Y (3, camera frame, mm), q (2, px), n (3, unit normal, camera frame)].
 *   pose: dY/dr_j = dRF_j X, dn/dr_j = dRF_j n_m (n_m = RF^T n: the model-frame normal),
 *         dY/dt_j = e_j, the focal length moves q only;
 *   shape mode i: dY = RF phi_i(v); the vertex normal n = m / |m|, m = sum of the incident
 *         faces' m_f = e1 x e2 (e1 = X1 - X0, e2 = X2 - X0), dm_f/dc_i = d1_i x e2 + e1 x d2_i
 *         (d1_i, d2_i: mode i's edge vectors), dn_m = (dm - n_m (n_m . dm)) / |m|, dn = RF dn_m;
 *   dq from dY through the camera: pinhole dq_x = f_x (dY_x - Y_x dY_z / z) / z (y alike),
 *         d q / d f = (Y_x / z, (f_y / f_x) Y_y / z); weak perspective dq_x = f_x dY_x,
 *         d q / d f = (Y_x, (f_y / f_x) Y_y).
 * pc: RF (9, row-major), dRF (27: j, row, column), fx, fy (the pose's focal length applied).
 * modes (Kmodel, N, 3): the model's shape modes; vf_start (N+1) / vf_face: the faces
 * incident to each vertex; X (N,3) the blended shape (model frame), Y (N,3) camera frame,
 * nrm (N,3) camera-frame unit normals, nlen (N,) |m|.
 */
__kernel void vertex_deriv(__global const int *rows, __global const int *nrows_buf, __global const float *X,
                           __global const float *Y, __global const float *nrm, __global const float *nlen,
                           __global const float *modes, int nverts, __global const int *tris,
                           __global const int *vf_start, __global const int *vf_face,
                           __constant float *pc, int K, int GP, int weak, __global float *D)
{
    /* rows by work-group in turn (row = local id x groups + group): the launch covers all the
     * vertices but only the first nrows rows are listed, and PoCL's CPU device gives each
     * thread a contiguous range of work-groups: with rows in launch order one thread got most
     * of them (measured 2.3 vs 1.2 ms at 8 modes) */
    int i = get_local_id(0) * get_num_groups(0) + get_group_id(0);
    if (i >= nrows_buf[0]) return;
    int v = rows[i];
    float RF[9];
    for (int a = 0; a < 9; ++a) RF[a] = pc[a];
    float fx = pc[36], fy = pc[37];
    float Xv[3] = {X[3 * v], X[3 * v + 1], X[3 * v + 2]};
    float Yv[3] = {Y[3 * v], Y[3 * v + 1], Y[3 * v + 2]};
    float nc[3] = {nrm[3 * v], nrm[3 * v + 1], nrm[3 * v + 2]};
    float nm[3];
    for (int b = 0; b < 3; ++b) nm[b] = nc[0] * RF[b] + nc[1] * RF[3 + b] + nc[2] * RF[6 + b];
    float iz = 1.0f / Yv[2], ratio = fy / fx;
    __global float *out = D + (long)i * 8 * GP;
    int G = 7 + K;
    /* store parameter g's entries, dq from dY through the camera (g != 6) */
#define STORE_G(g, dY, dn, dqx_, dqy_)                                                       \
    out[0 * GP + (g)] = dY[0]; out[1 * GP + (g)] = dY[1]; out[2 * GP + (g)] = dY[2];        \
    out[3 * GP + (g)] = dqx_; out[4 * GP + (g)] = dqy_;                                      \
    out[5 * GP + (g)] = dn[0]; out[6 * GP + (g)] = dn[1]; out[7 * GP + (g)] = dn[2];
#define DQ(dY, dqx, dqy)                                                                      \
    if (weak) { dqx = fx * dY[0]; dqy = fy * dY[1]; }                                         \
    else { float dz = dY[2] * iz; dqx = fx * iz * (dY[0] - Yv[0] * dz); dqy = fy * iz * (dY[1] - Yv[1] * dz); }
    for (int g = 0; g < 7; ++g) {                                   /* the pose */
        float dY[3] = {0.0f, 0.0f, 0.0f}, dn[3] = {0.0f, 0.0f, 0.0f}, dqx, dqy;
        if (g < 3) {
            for (int a = 0; a < 3; ++a) {
                __constant float *Mr = pc + 9 + 9 * g + 3 * a;
                dY[a] = Mr[0] * Xv[0] + Mr[1] * Xv[1] + Mr[2] * Xv[2];
                dn[a] = Mr[0] * nm[0] + Mr[1] * nm[1] + Mr[2] * nm[2];
            }
        } else if (g < 6) {
            dY[g - 3] = 1.0f;
        }
        if (g == 6) {
            dqx = weak ? Yv[0] : Yv[0] * iz;
            dqy = weak ? ratio * Yv[1] : ratio * Yv[1] * iz;
        } else {
            DQ(dY, dqx, dqy)
        }
        STORE_G(g, dY, dn, dqx, dqy)
    }
    /* the shape modes, 8 at a time: each incident face's edge vectors are loaded once for
     * the 8 modes (the modes' edge vectors differ per mode) */
    float il = 1.0f / nlen[v];
    for (int k0 = 0; k0 < K; k0 += 8) {
        int nk = min(8, K - k0);
        float dm[8][3];
        for (int kk = 0; kk < 8; ++kk) dm[kk][0] = dm[kk][1] = dm[kk][2] = 0.0f;
        for (int f = vf_start[v]; f < vf_start[v + 1]; ++f) {
            int t = vf_face[f], t0 = tris[3 * t], t1 = tris[3 * t + 1], t2 = tris[3 * t + 2];
            float e1[3], e2[3];
            for (int a = 0; a < 3; ++a) {
                e1[a] = X[3 * t1 + a] - X[3 * t0 + a];
                e2[a] = X[3 * t2 + a] - X[3 * t0 + a];
            }
            for (int kk = 0; kk < nk; ++kk) {
                __global const float *phi = modes + (long)(k0 + kk) * nverts * 3;
                float d1[3], d2[3];
                for (int a = 0; a < 3; ++a) {
                    d1[a] = phi[3 * t1 + a] - phi[3 * t0 + a];
                    d2[a] = phi[3 * t2 + a] - phi[3 * t0 + a];
                }
                for (int a = 0; a < 3; ++a) {
                    int a1 = (a + 1) % 3, a2 = (a + 2) % 3;
                    dm[kk][a] += d1[a1] * e2[a2] - d1[a2] * e2[a1] + e1[a1] * d2[a2] - e1[a2] * d2[a1];
                }
            }
        }
        for (int kk = 0; kk < nk; ++kk) {
            __global const float *phi = modes + (long)(k0 + kk) * nverts * 3;
            float along = nm[0] * dm[kk][0] + nm[1] * dm[kk][1] + nm[2] * dm[kk][2];
            float dnm[3], ph[3] = {phi[3 * v], phi[3 * v + 1], phi[3 * v + 2]}, dY[3], dn[3], dqx, dqy;
            for (int a = 0; a < 3; ++a) dnm[a] = (dm[kk][a] - nm[a] * along) * il;
            for (int a = 0; a < 3; ++a) {
                dY[a] = RF[3 * a] * ph[0] + RF[3 * a + 1] * ph[1] + RF[3 * a + 2] * ph[2];
                dn[a] = RF[3 * a] * dnm[0] + RF[3 * a + 1] * dnm[1] + RF[3 * a + 2] * dnm[2];
            }
            DQ(dY, dqx, dqy)
            STORE_G(7 + k0 + kk, dY, dn, dqx, dqy)
        }
    }
    for (int g = G; g < GP; ++g) {                                  /* zero padding */
        float z[3] = {0.0f, 0.0f, 0.0f};
        STORE_G(g, z, z, 0.0f, 0.0f)
    }
#undef STORE_G
#undef DQ
}
