/* Fused CPU kernels for the two gather-heavy stages of Fast-MVSNet at inference, and for fusion
 * (at the end of this file).
 *
 * Why hand-written: in eager PyTorch each stage is ~40 separate tensor operations (projection,
 * tap indices and weights, embedding_bag gathers, running sums), each writing a full intermediate
 * to memory; the fused loops below keep every intermediate in registers and read each feature
 * vector once. PyTorch offers no fused gather-reduce for this (torch.compile would, at the cost of
 * a long compile in every new process). The pure-torch code in cost_volume.py / gauss_newton.py
 * stays the reference (training, CUDA, machines without a C compiler); the tests check that both
 * give the same numbers. Conventions are those of geometry.py: pixel centres at +0.5, bilinear
 * sampling at x = u - 0.5 with zero padding, depth = z, uv = K (x/z, y/z, 1) with z >= 1e-8.
 *
 * Built by kernels.py with the system C compiler (-O3 -fopenmp), loaded with ctypes; float32 only.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <omp.h>

#define INLINE static inline __attribute__((always_inline))

#define CMAX 64   /* most channels a kernel handles (32 and 48 are used) */

/* The 4 bilinear taps of position (u, v) in an h x w image, (x0, y0), (x0+1, y0), (x0, y0+1),
 * (x0+1, y0+1): pixel offsets (row-major) and weights, with weight 0 (and offset 0) for taps
 * outside the image. Returns 0 when the position is non-finite or every tap is outside. */
INLINE int bilinear(float u, float v, int h, int w, int64_t *off, float *wt) {
    float x = u - 0.5f, y = v - 0.5f;
    if (!(x > -1.0f && x < (float)w && y > -1.0f && y < (float)h)) return 0;
    float xf = floorf(x), yf = floorf(y);
    int x0 = (int)xf, y0 = (int)yf;
    float fx = x - xf, fy = y - yf, gx = 1.0f - fx, gy = 1.0f - fy;
    const float ws[4] = {gy * gx, gy * fx, fy * gx, fy * fx};
    for (int t = 0; t < 4; t++) {
        int xx = x0 + (t & 1), yy = y0 + (t >> 1);
        int ok = xx >= 0 && xx < w && yy >= 0 && yy < h;
        off[t] = ok ? (int64_t)yy * w + xx : 0;
        wt[t] = ok ? ws[t] : 0.0f;
    }
    return 1;
}

/* f [C] = the bilinear sample of a channels-last table at (u, v); zeros outside. */
INLINE void sample(const float *tab, int h, int w, const int C, float u, float v, float *restrict f) {
    int64_t off[4]; float wt[4];
    if (!bilinear(u, v, h, w, off, wt)) {
        for (int c = 0; c < C; c++) f[c] = 0.0f;
        return;
    }
    const float *r0 = tab + off[0] * C, *r1 = tab + off[1] * C, *r2 = tab + off[2] * C, *r3 = tab + off[3] * C;
    for (int c = 0; c < C; c++) f[c] = wt[0] * r0[c] + wt[1] * r1[c] + wt[2] * r2[c] + wt[3] * r3[c];
}

/* Project ray * d into source view with rotation M (3x3, src_from_ref), translation b and
 * intrinsics K (3x3), as geometry.transform + project_normalized. xyz out for the derivative. */
INLINE void project(const float *M, const float *b, const float *K, const float *ray, float d,
                           float *u, float *v, float *xyz) {
    float px = ray[0] * d, py = ray[1] * d, pz = ray[2] * d;
    float x = M[0] * px + M[1] * py + M[2] * pz + b[0];
    float y = M[3] * px + M[4] * py + M[5] * pz + b[1];
    float z = M[6] * px + M[7] * py + M[8] * pz + b[2];
    xyz[0] = x; xyz[1] = y; xyz[2] = z;
    float zc = z < 1e-8f ? 1e-8f : z;
    float nx = x / zc, ny = y / zc;
    *u = K[0] * nx + K[1] * ny + K[2];
    *v = K[3] * nx + K[4] * ny + K[5];
}

/* Variance cost volume on the sample grid.
 * f_ref [N, C]: reference features at the samples; rays [N, 3]: K_ref^-1 (u, v, 1) of the samples;
 * tables [S, h, w, C]: source features, channels-last; M [S, 9], b [S, 3]: src_from_ref;
 * K [S, 9]: source intrinsics at the table's resolution; depths [D].
 * -> cost [D, N, C] = mean over V = S + 1 views of f^2 minus the square of the mean of f. */
INLINE void cost_volume_body(const float *f_ref, const float *rays, const float *tables, const float *M,
                             const float *b, const float *K, const float *depths, int N, const int C, int S,
                             int h, int w, int D, float *cost, int threads) {
    const float inv_v = 1.0f / (float)(S + 1);
    const int64_t plane = (int64_t)h * w * C;
    /* Tiles of TILE samples, all depths of a tile in a row: the source features a tile's epipolar
     * segments touch stay in cache across the depths (one pass over every table per depth is
     * memory-bound: 4 x 10 MB per depth at 1280x960). */
    const int TILE = 256;
    const int tiles = (N + TILE - 1) / TILE;
    #pragma omp parallel for schedule(dynamic, 1) num_threads(threads)
    for (int tile = 0; tile < tiles; tile++)
    for (int di = 0; di < D; di++)
    for (int n = tile * TILE; n < (tile + 1) * TILE && n < N; n++) {
        const int64_t dn = (int64_t)di * N + n;
        float acc[CMAX], acc_sq[CMAX], f[CMAX];
        const float *fr = f_ref + (int64_t)n * C;
        for (int c = 0; c < C; c++) { acc[c] = fr[c]; acc_sq[c] = fr[c] * fr[c]; }
        for (int s = 0; s < S; s++) {
            float u, v, xyz[3];
            project(M + 9 * s, b + 3 * s, K + 9 * s, rays + 3 * (int64_t)n, depths[di], &u, &v, xyz);
            sample(tables + s * plane, h, w, C, u, v, f);
            for (int c = 0; c < C; c++) { acc[c] += f[c]; acc_sq[c] += f[c] * f[c]; }
        }
        float *out = cost + dn * C;
        for (int c = 0; c < C; c++) {
            float mean = acc[c] * inv_v;
            out[c] = acc_sq[c] * inv_v - mean * mean;
        }
    }
}

/* Residual and Jacobian sums of one view at (u, v): r = F(u, v) - f0 (bilinear, zeros outside) and
 * J = dF/du du/dd + dF/dv dv/dd, with dF/du = (F(u+1, v) - F(u-1, v)) / 2 (and the same along v)
 * of bilinear samples: fixed weights on the 4x4 stencil around (x0, y0) without its corners
 * (gauss_newton.jacobian_taps). -> sums over the channels of J r, J J and |r|. */
INLINE void residual_jacobian(const float *tab, int h, int w, const int C, float u, float v, float du, float dv,
                              const float *restrict f0, float *jtr, float *jtj, float *l1) {
    float x = u - 0.5f, y = v - 0.5f;
    float a = 0.0f, bb = 0.0f, l = 0.0f;
    if (!(x > -2.0f && x < (float)w + 1.0f && y > -2.0f && y < (float)h + 1.0f)) {
        for (int c = 0; c < C; c++) l += fabsf(f0[c]);       /* F = 0 and J = 0 out here */
        *jtr = 0.0f; *jtj = 0.0f; *l1 = l;
        return;
    }
    float xf = floorf(x), yf = floorf(y);
    int x0 = (int)xf, y0 = (int)yf;
    float fx = x - xf, fy = y - yf, gx = 1.0f - fx, gy = 1.0f - fy;
    float hu = du * 0.5f, hv = dv * 0.5f;
    const float ru[2] = {hu * gy, hu * fy}, cu[4] = {-gx, -fx, gx, fx};   /* rows y0, y0+1; cols x0-1..x0+2 */
    const float cv[2] = {hv * gx, hv * fx}, rv[4] = {-gy, -fy, gy, fy};   /* cols x0, x0+1; rows y0-1..y0+2 */
    const float bw[2][2] = {{gy * gx, gy * fx}, {fy * gx, fy * fx}};      /* bilinear weights of the 2x2 centre */
    const float *rows[12]; float wj[12], wb[12];
    int t = 0;
    for (int dy = -1; dy <= 2; dy++) {
        for (int dx = -1; dx <= 2; dx++) {
            int in_u = (dy == 0 || dy == 1), in_v = (dx == 0 || dx == 1);
            if (!in_u && !in_v) continue;
            int yy = y0 + dy, xx = x0 + dx;
            int ok = yy >= 0 && yy < h && xx >= 0 && xx < w;
            float wgt = 0.0f;
            if (in_u) wgt = ru[dy] * cu[dx + 1];
            if (in_v) wgt += cv[dx] * rv[dy + 1];
            rows[t] = ok ? tab + ((int64_t)yy * w + xx) * C : tab;
            wj[t] = ok ? wgt : 0.0f;
            wb[t] = (ok && in_u && in_v) ? bw[dy][dx] : 0.0f;
            t++;
        }
    }
    /* stencil order (dy, dx): 0:(-1,0) 1:(-1,1) 2:(0,-1) 3:(0,0) 4:(0,1) 5:(0,2) 6:(1,-1) 7:(1,0)
     * 8:(1,1) 9:(1,2) 10:(2,0) 11:(2,1); the bilinear taps are 3, 4, 7, 8. */
    for (int c = 0; c < C; c++) {
        float f = wb[3] * rows[3][c] + wb[4] * rows[4][c] + wb[7] * rows[7][c] + wb[8] * rows[8][c];
        float j = 0.0f;
        for (int k = 0; k < 12; k++) j += wj[k] * rows[k][c];
        float r = f - f0[c];
        a += j * r; bb += j * j; l += fabsf(r);
    }
    *jtr = a; *jtj = bb; *l1 = l;
}

/* One Gauss-Newton step on depth (gauss_newton.py). depth [P]; rays [P, 3] (K_ref^-1 (u, v, 1));
 * f_ref [P, C]; tables [S, h, w, C] (h * w = P); M, b, K as in cost_volume_variance.
 * -> refined [P]: d - sum J r / (sum J J + eps), kept where sum |r| at the new depth is smaller. */
INLINE void gauss_newton_body(const float *depth, const float *rays, const float *f_ref, const float *tables,
                              const float *M, const float *b, const float *K, int h, int w, const int C, int S,
                              float eps, float *refined, int threads) {
    const int64_t P = (int64_t)h * w, plane = P * C;
    #pragma omp parallel for schedule(static) num_threads(threads)
    for (int64_t p = 0; p < P; p++) {
        float f[CMAX];
        const float *f0 = f_ref + p * C, *ray = rays + 3 * p;
        float d = depth[p], jtr = 0.0f, jtj = 0.0f, res_old = 0.0f;
        for (int s = 0; s < S; s++) {
            const float *Ms = M + 9 * s, *Ks = K + 9 * s, *tab = tables + s * plane;
            float u, v, xyz[3];
            project(Ms, b + 3 * s, Ks, ray, d, &u, &v, xyz);
            /* d xyz / d depth = M ray; d (x/z, y/z) / d depth; then K's upper-left 2x2 */
            float ax = Ms[0] * ray[0] + Ms[1] * ray[1] + Ms[2] * ray[2];
            float ay = Ms[3] * ray[0] + Ms[4] * ray[1] + Ms[5] * ray[2];
            float az = Ms[6] * ray[0] + Ms[7] * ray[1] + Ms[8] * ray[2];
            float z = xyz[2] < 1e-6f ? 1e-6f : xyz[2];
            float dnx = (ax * z - xyz[0] * az) / (z * z), dny = (ay * z - xyz[1] * az) / (z * z);
            float du = Ks[0] * dnx + Ks[1] * dny, dv = Ks[3] * dnx + Ks[4] * dny;
            float a, bb, l1;
            residual_jacobian(tab, h, w, C, u, v, du, dv, f0, &a, &bb, &l1);
            jtr += a; jtj += bb; res_old += l1;
        }
        float d_new = d - jtr / (jtj + eps), res_new = 0.0f;
        for (int s = 0; s < S; s++) {
            float u, v, xyz[3];
            project(M + 9 * s, b + 3 * s, K + 9 * s, ray, d_new, &u, &v, xyz);
            sample(tables + s * plane, h, w, C, u, v, f);
            for (int c = 0; c < C; c++) res_new += fabsf(f[c] - f0[c]);
        }
        refined[p] = res_new < res_old ? d_new : d;
    }
}

/* The Gauss-Newton feature table of one view: conv1 [h, w, C1] beside conv2 [h/2, w/2, C2]
 * resized to h x w bilinearly (F.interpolate, align_corners=False: source y = (i + 0.5) / 2 - 0.5,
 * clamped at 0, in PyTorch's order of operations) -> out [h, w, C1 + C2]. */
void gn_feature_map(const float *conv1, const float *conv2, int h, int w, int C1, int C2, float *out, int threads) {
    const int h2 = h / 2, w2 = w / 2, C = C1 + C2;
    #pragma omp parallel for schedule(static) num_threads(threads)
    for (int i = 0; i < h; i++) {
        float sy = (i + 0.5f) * 0.5f - 0.5f;
        if (sy < 0.0f) sy = 0.0f;
        int y0 = (int)sy, y1 = y0 + 1 < h2 ? y0 + 1 : h2 - 1;
        float ly1 = sy - (float)y0, ly0 = 1.0f - ly1;
        for (int j = 0; j < w; j++) {
            float sx = (j + 0.5f) * 0.5f - 0.5f;
            if (sx < 0.0f) sx = 0.0f;
            int x0 = (int)sx, x1 = x0 + 1 < w2 ? x0 + 1 : w2 - 1;
            float lx1 = sx - (float)x0, lx0 = 1.0f - lx1;
            float *o = out + ((int64_t)i * w + j) * C;
            const float *c1 = conv1 + ((int64_t)i * w + j) * C1;
            for (int c = 0; c < C1; c++) o[c] = c1[c];
            const float *a = conv2 + ((int64_t)y0 * w2 + x0) * C2, *bq = conv2 + ((int64_t)y0 * w2 + x1) * C2;
            const float *cq = conv2 + ((int64_t)y1 * w2 + x0) * C2, *dq = conv2 + ((int64_t)y1 * w2 + x1) * C2;
            for (int c = 0; c < C2; c++)
                o[C1 + c] = ly0 * (lx0 * a[c] + lx1 * bq[c]) + ly1 * (lx0 * cq[c] + lx1 * dq[c]);
        }
    }
}

/* Entry points: the channel counts of Fast-MVSNet (32 for the cost volume, 48 for Gauss-Newton) get
 * their own compiled copies with C known, so the channel loops are fully vectorised. */
void cost_volume_variance(const float *f_ref, const float *rays, const float *tables, const float *M,
                          const float *b, const float *K, const float *depths, int N, int C, int S, int h,
                          int w, int D, float *cost, int threads) {
    if (C == 32) cost_volume_body(f_ref, rays, tables, M, b, K, depths, N, 32, S, h, w, D, cost, threads);
    else cost_volume_body(f_ref, rays, tables, M, b, K, depths, N, C, S, h, w, D, cost, threads);
}

void gauss_newton(const float *depth, const float *rays, const float *f_ref, const float *tables,
                  const float *M, const float *b, const float *K, int h, int w, int C, int S, float eps,
                  float *refined, int threads) {
    if (C == 48) gauss_newton_body(depth, rays, f_ref, tables, M, b, K, h, w, 48, S, eps, refined, threads);
    else gauss_newton_body(depth, rays, f_ref, tables, M, b, K, h, w, C, S, eps, refined, threads);
}

/* ---------------------------------------------------------------------------------------------
 * Fusion of one reference view (fusion/filters.py's geometric filter, normals and PLY records in one pass).
 *
 * Why hand-written: the torch code makes ~25 full-size temporaries per neighbour (projection,
 * grid_sample, the tests, running sums) and another ~40 for the normals; fusion is memory-bound,
 * and this loop reads each survivor's neighbours' taps once. The torch code in fusion/filters.py stays the
 * reference (CUDA, no compiler, FASTMVS_KERNELS=0); tests check both give the same points.
 *
 * depth [h, w]: the reference's filtered depth (0 = not a photometric survivor); kinv [9]: its
 * inverse intrinsics (pixel centres at +0.5); per neighbour n: inv[n] [hs[n], ws[n]] its inverse
 * filtered depth (0 = invalid), proj[n] [12] = K_n R_nr (9) and K_n t_nr (3) so that q = proj * x
 * gives (u z, v z, z) in neighbour pixels, centre[n] [3] its camera centre in the reference frame.
 * Neighbour depth at (u, v): bilinear in inverse depth over the four taps at (u - 0.5, v - 0.5),
 * used only when the in-image valid taps hold >= 1 - 1e-4 of the weight (as grid_sample on
 * (inv * valid, valid) with zero padding). Rules as fusion.filters._fuse_reference (paper != 0: eta).
 * world [12]: world_from_ref R (9), t (3). rgb [h, w, 3]. Writes the kept points in raster order:
 * rec [M, 27] (x y z nx ny nz float32 LE, r g b uint8: the PLY vertex), pix [M]; returns M.
 * Rows are shared among `threads` threads (dynamic: a thread on a busy core takes fewer rows); each
 * row writes at the offset of its first survivor, then the rows are compacted in order, so the
 * output is the same for any thread count. */
#define FUSE_REC 27

INLINE void fuse_point_normal(const float *depth, int h, int w, const float *kinv, int i, int j,
                              const float *x, float *n) {
    /* one-sided differences along u (dim 1) and v (dim 0): the side with a valid neighbour and the
     * smaller depth change (ties: forward), as fusion.depth_normals */
    float d0 = depth[(int64_t)i * w + j];
    float du[3] = {0, 0, 0}, dv[3] = {0, 0, 0};
    int ok_u = 0, ok_v = 0;
    for (int axis = 0; axis < 2; axis++) {
        float best_dz = INFINITY; int best = 0;
        for (int side = 0; side < 2; side++) {          /* 0: forward (k+1), 1: backward (k-1) */
            int ii = i + (axis == 1 ? (side ? -1 : 1) : 0), jj = j + (axis == 0 ? (side ? -1 : 1) : 0);
            if (ii < 0 || ii >= h || jj < 0 || jj >= w) continue;
            float d1 = depth[(int64_t)ii * w + jj];
            if (!(d1 > 0.0f)) continue;
            float dz = fabsf(d1 - d0);
            if (side == 0 ? dz <= best_dz : dz < best_dz) { best_dz = dz; best = side ? -1 : 1; }
        }
        if (best == 0) continue;
        int ii = i + (axis == 1 ? best : 0), jj = j + (axis == 0 ? best : 0);
        float uu = jj + 0.5f, vv = ii + 0.5f, d1 = depth[(int64_t)ii * w + jj];
        float y[3] = {(kinv[0] * uu + kinv[1] * vv + kinv[2]) * d1, (kinv[3] * uu + kinv[4] * vv + kinv[5]) * d1,
                      (kinv[6] * uu + kinv[7] * vv + kinv[8]) * d1};
        float *dd = axis == 0 ? du : dv;
        for (int c = 0; c < 3; c++) dd[c] = best > 0 ? y[c] - x[c] : x[c] - y[c];
        if (axis == 0) ok_u = 1; else ok_v = 1;
    }
    float c0 = du[1] * dv[2] - du[2] * dv[1], c1 = du[2] * dv[0] - du[0] * dv[2], c2 = du[0] * dv[1] - du[1] * dv[0];
    float sq = c0 * c0 + c1 * c1 + c2 * c2;
    if (ok_u && ok_v && sq > 0.0f) {
        float r = 1.0f / sqrtf(sq);
        n[0] = c0 * r; n[1] = c1 * r; n[2] = c2 * r;
    } else {
        float xs = x[0] * x[0] + x[1] * x[1] + x[2] * x[2];
        float r = -1.0f / sqrtf(xs > 1e-30f ? xs : 1e-30f);
        n[0] = x[0] * r; n[1] = x[1] * r; n[2] = x[2] * r;
    }
    if (n[0] * x[0] + n[1] * x[1] + n[2] * x[2] > 0.0f) { n[0] = -n[0]; n[1] = -n[1]; n[2] = -n[2]; }
}

int64_t fuse_reference(const float *depth, int h, int w, const float *kinv, int S, const float *const *inv,
                       const int *hs, const int *ws, const float *proj, const float *centre, int paper,
                       float rel_depth, float eta, float f_ref, int views, const float *world,
                       const uint8_t *rgb, uint8_t *rec, int64_t *pix, int threads) {
    float cnorm[64];
    for (int s = 0; s < S && s < 64; s++) {
        const float *c = centre + 3 * s;
        cnorm[s] = sqrtf(c[0] * c[0] + c[1] * c[1] + c[2] * c[2]);
    }
    int64_t *row_start = (int64_t *)malloc(sizeof(int64_t) * (h + 1));
    int64_t *row_kept = (int64_t *)malloc(sizeof(int64_t) * (h + 1));
    if (!row_start || !row_kept) { free(row_start); free(row_kept); return -1; }
    row_start[0] = 0;
    for (int i = 0; i < h; i++) {
        int64_t c = 0;
        for (int j = 0; j < w; j++) c += depth[(int64_t)i * w + j] > 0.0f;
        row_start[i + 1] = row_start[i] + c;
    }
    #pragma omp parallel for schedule(dynamic, 4) num_threads(threads)
    for (int i = 0; i < h; i++) {
        int64_t m = row_start[i];
        for (int j = 0; j < w; j++) {
            int64_t p = (int64_t)i * w + j;
            float d = depth[p];
            if (!(d > 0.0f)) continue;
            float uu = j + 0.5f, vv = i + 0.5f;
            float x[3] = {(kinv[0] * uu + kinv[1] * vv + kinv[2]) * d, (kinv[3] * uu + kinv[4] * vv + kinv[5]) * d,
                          (kinv[6] * uu + kinv[7] * vv + kinv[8]) * d};
            float inv_ref = 1.0f / d;
            int count = 0, seen = 0;
            float s_sum = 0.0f, c_sum[3] = {0.0f, 0.0f, 0.0f};
            for (int s = 0; s < S && s < 64; s++) {
                const float *P = proj + 12 * s;
                float qx = P[0] * x[0] + P[1] * x[1] + P[2] * x[2] + P[9];
                float qy = P[3] * x[0] + P[4] * x[1] + P[5] * x[2] + P[10];
                float z = P[6] * x[0] + P[7] * x[1] + P[8] * x[2] + P[11];
                if (!(z > 0.0f)) continue;                          /* behind: neither seen nor consistent */
                float zc = z > 1e-12f ? z : 1e-12f;
                float u = qx / zc, v = qy / zc;
                const int hn = hs[s], wn = ws[s];
                int in_frame = u >= 0.0f && u <= (float)wn && v >= 0.0f && v <= (float)hn;
                float inv_j = 0.0f, wsum = 0.0f;
                float fx = u - 0.5f, fy = v - 0.5f;
                if (fx > -1.0f && fx < (float)wn && fy > -1.0f && fy < (float)hn) {
                    float xf = floorf(fx), yf = floorf(fy);
                    int x0 = (int)xf, y0 = (int)yf;
                    float ax = fx - xf, ay = fy - yf;
                    const float wt[4] = {(1.0f - ay) * (1.0f - ax), (1.0f - ay) * ax, ay * (1.0f - ax), ay * ax};
                    const float *map = inv[s];
                    for (int t = 0; t < 4; t++) {
                        int xx = x0 + (t & 1), yy = y0 + (t >> 1);
                        if (xx < 0 || xx >= wn || yy < 0 || yy >= hn) continue;
                        float a = map[(int64_t)yy * wn + xx];
                        if (a > 0.0f) { inv_j += wt[t] * a; wsum += wt[t]; }
                    }
                }
                int sampled = wsum > 1.0f - 1e-4f && inv_j > 0.0f;
                float prod = inv_j * z;
                float sj = 1.0f / (prod > 1e-30f ? prod : 1e-30f);      /* D_j(p') / z_j */
                const float *c = centre + 3 * s;
                int cons;
                if (paper) {
                    float z_ref = c[2] + sj * (d - c[2]);
                    cons = sampled && z_ref > 0.0f && (f_ref * cnorm[s]) * fabsf(inv_ref - 1.0f / z_ref) < eta;
                } else {
                    cons = sampled && fabsf(sj - 1.0f) < rel_depth;
                    int hidden = sampled && sj < 1.0f - rel_depth;
                    seen += in_frame && !hidden;
                }
                if (cons) {
                    count++;
                    s_sum += sj;
                    float k = 1.0f - sj;
                    c_sum[0] += c[0] * k; c_sum[1] += c[1] * k; c_sum[2] += c[2] * k;
                }
            }
            int need = paper ? views : (seen < views ? seen : views);
            if (!paper && need < 1) need = 1;
            if (count < need) continue;
            float r = 1.0f / (1.0f + (float)count), g = 1.0f + s_sum;
            float pr[3] = {(x[0] * g + c_sum[0]) * r, (x[1] * g + c_sum[1]) * r, (x[2] * g + c_sum[2]) * r};
            float n[3], out[6];
            fuse_point_normal(depth, h, w, kinv, i, j, x, n);
            for (int k = 0; k < 3; k++) {
                out[k] = world[3 * k] * pr[0] + world[3 * k + 1] * pr[1] + world[3 * k + 2] * pr[2] + world[9 + k];
                out[3 + k] = world[3 * k] * n[0] + world[3 * k + 1] * n[1] + world[3 * k + 2] * n[2];
            }
            uint8_t *o = rec + m * FUSE_REC;
            memcpy(o, out, 24);
            o[24] = rgb[3 * p]; o[25] = rgb[3 * p + 1]; o[26] = rgb[3 * p + 2];
            pix[m++] = p;
        }
        row_kept[i] = m - row_start[i];
    }
    int64_t m = 0;
    for (int i = 0; i < h; i++) {   /* compaction in row order: row_start[i] >= m */
        memmove(rec + m * FUSE_REC, rec + row_start[i] * FUSE_REC, (size_t)row_kept[i] * FUSE_REC);
        memmove(pix + m, pix + row_start[i], (size_t)row_kept[i] * sizeof(int64_t));
        m += row_kept[i];
    }
    free(row_start);
    free(row_kept);
    return m;
}
