/* Stream compaction for the Jacobian's pixel and vertex lists, on the device (issue 11: the
 * host read the whole triangle-id image back in the middle of every Jacobian, waited for the
 * raster passes to build the lists with NumPy and uploaded them again).
 *
 * Deterministic and order-preserving (the lists equal NumPy's flatnonzero, so the Jacobian
 * and its sums are bit for bit those of host-built lists): the n items are cut into chunks of
 * `chunk`; count_* counts each chunk's selected items, scan_counts turns the counts into
 * exclusive offsets (one work-item; a few hundred chunks) and writes the total to total[0],
 * compact_* writes each chunk's selected indices in order from its offset.
 *
 * Pixels: selected where mask[o] != 0 and tri_id[o] >= 0 (a face pixel of the support);
 * compact_pixels also flags the three vertices of each selected pixel's triangle in vflag
 * (all writers store 1, so the races are benign; vflag must be zero before).
 * Vertices: selected where vflag[v] != 0; compact_vertices writes rows (the selected vertices
 * in order) and vrow[v] = the row of vertex v (only for selected v).
 */
__kernel void count_pixels(__global const uchar *mask, __global const int *tri_id, int n, int chunk,
                           __global int *counts)
{
    int g = get_global_id(0), i0 = g * chunk, i1 = min(i0 + chunk, n), c = 0;
    if (i0 >= n) return;
    for (int o = i0; o < i1; ++o) c += (mask[o] != 0) & (tri_id[o] >= 0);
    counts[g] = c;
}

__kernel void count_flags(__global const int *flag, int n, int chunk, __global int *counts)
{
    int g = get_global_id(0), i0 = g * chunk, i1 = min(i0 + chunk, n), c = 0;
    if (i0 >= n) return;
    for (int v = i0; v < i1; ++v) c += flag[v] != 0;
    counts[g] = c;
}

__kernel void scan_counts(__global int *counts, int nchunks, __global int *total)
{
    if (get_global_id(0) != 0) return;
    int s = 0;
    for (int g = 0; g < nchunks; ++g) {
        int c = counts[g];
        counts[g] = s;
        s += c;
    }
    total[0] = s;
}

__kernel void compact_pixels(__global const uchar *mask, __global const int *tri_id, int n, int chunk,
                             __global const int *offsets, __global int *pix, __global const int *tris,
                             __global int *vflag)
{
    int g = get_global_id(0), i0 = g * chunk, i1 = min(i0 + chunk, n);
    if (i0 >= n) return;
    int k = offsets[g];
    for (int o = i0; o < i1; ++o) {
        int t = tri_id[o];
        if (mask[o] == 0 || t < 0) continue;
        pix[k++] = o;
        vflag[tris[3 * t]] = 1;
        vflag[tris[3 * t + 1]] = 1;
        vflag[tris[3 * t + 2]] = 1;
    }
}

__kernel void compact_vertices(__global const int *vflag, int n, int chunk, __global const int *offsets,
                               __global int *rows, __global int *vrow)
{
    int g = get_global_id(0), i0 = g * chunk, i1 = min(i0 + chunk, n);
    if (i0 >= n) return;
    int k = offsets[g];
    for (int v = i0; v < i1; ++v) {
        if (vflag[v] == 0) continue;
        vrow[v] = k;
        rows[k++] = v;
    }
}
