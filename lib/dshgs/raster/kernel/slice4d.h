// 4D Gaussians sliced at a time t (stage 06): forward, hand-derived backward, and the
// marginal cull. Part of cpu_kernel.cpp's one translation unit: included, in order, inside
// its anonymous namespace, after the system headers. Not a standalone header.
//
// The maths is gaussians4d/slicing.py's slice_at, step for step (see its docstring):
//   a = normalize(q_l), b = normalize(q_r)   norm^2 floored at 1e-24 (no gradient there)
//   R = M_l(a) M_r(b),  L = R diag(s),  s = exp(log_scales)
//   l_t = L[3,:],  std = sqrt(max(|l_t|^2, min_std^2)),  u = l_t / std
//   w = L_x u [3],  z = (t - mu_t) / std
//   mean = mu_xyz + w z,  M = L_x - w u^T [3,4],  cov = M M^T,  p = exp(-z^2 / 2)
// M_l and M_r are signed permutations of the quaternion's components: entry (i, j) is
// sign * q[i ^ j] (the tables below), which makes both their products and their
// gradients short loops.
//
// Each Gaussian is evaluated in double whatever the tensors' dtype (about 300 flops
// forward, 900 backward; one Gaussian per loop iteration, OpenMP over Gaussians): the
// float32 PyTorch reference agrees to its own rounding, and tiny |l_t| or huge scales do
// not lose the fused op more digits than they lose the reference. The backward recomputes
// the forward instead of saving [M,4,4] intermediates (cheaper than the memory traffic).
//
// Rows can be gathered through `index` (int64 [M], distinct rows, as torch.nonzero gives):
// row m of the outputs is Gaussian index[m]; the backward then writes full-size gradients
// (zero except at the indexed rows), the dense gradients Adam wants, without PyTorch's
// gather / index_put_ pair per parameter.

constexpr double SLICE_QUAT_MIN_NORM2 = 1e-24;  // normalize_quat's floor (norm 1e-12)

// signs of M_l(q) and M_r(q) entries (i, j) = sign * q[i ^ j]; slicing.left_matrix /
// right_matrix written as tables.
constexpr double SLICE_SIGN_L[16] = {1, -1, -1, -1,  1, 1, -1, 1,  1, 1, 1, -1,  1, -1, 1, 1};
constexpr double SLICE_SIGN_R[16] = {1, 1, 1, 1,  -1, 1, -1, 1,  -1, 1, 1, -1,  -1, -1, 1, 1};

struct Slice4DState {
    double a[4], b[4], inv_l, inv_r;  // unit quaternions and 1 / (floored) norms
    bool clamp_l, clamp_r;            // norm floor active (then no gradient through it)
    double Ml[16], Mr[16], R[16], s[4], L[16];
    double v2, std_t, u[4], w[3], z, p;
    bool std_clamped;                 // |l_t| below min_std (then no gradient through it)
    double M[12];
};

inline void slice_normalize(const double* q, double* qn, double& inv, bool& clamped) {
    const double n2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3];
    // clamp_min passes the gradient at equality, so "clamped" is strictly below the floor
    // (a NaN stays NaN, as through clamp_min)
    clamped = n2 < SLICE_QUAT_MIN_NORM2;
    inv = 1.0 / std::sqrt(clamped ? SLICE_QUAT_MIN_NORM2 : n2);
    for (int i = 0; i < 4; ++i) qn[i] = q[i] * inv;
}

// The forward of one Gaussian from its raw parameters (already in double).
inline void slice_one(const double* xyz, double mu_t, const double* ls, const double* ql,
                      const double* qr, double t, double min_var, Slice4DState& st,
                      double* mean, double* cov) {
    slice_normalize(ql, st.a, st.inv_l, st.clamp_l);
    slice_normalize(qr, st.b, st.inv_r, st.clamp_r);
    for (int i = 0; i < 4; ++i)
        for (int j = 0; j < 4; ++j) {
            st.Ml[4 * i + j] = SLICE_SIGN_L[4 * i + j] * st.a[i ^ j];
            st.Mr[4 * i + j] = SLICE_SIGN_R[4 * i + j] * st.b[i ^ j];
        }
    for (int k = 0; k < 4; ++k) st.s[k] = std::exp(ls[k]);
    for (int i = 0; i < 4; ++i)
        for (int k = 0; k < 4; ++k) {
            double r = 0;
            for (int j = 0; j < 4; ++j) r += st.Ml[4 * i + j] * st.Mr[4 * j + k];
            st.R[4 * i + k] = r;
            st.L[4 * i + k] = r * st.s[k];
        }
    const double* lt = st.L + 12;
    st.v2 = lt[0] * lt[0] + lt[1] * lt[1] + lt[2] * lt[2] + lt[3] * lt[3];
    st.std_clamped = st.v2 < min_var;
    st.std_t = std::sqrt(st.std_clamped ? min_var : st.v2);
    for (int k = 0; k < 4; ++k) st.u[k] = lt[k] / st.std_t;
    for (int i = 0; i < 3; ++i) {
        double w = 0;
        for (int k = 0; k < 4; ++k) w += st.L[4 * i + k] * st.u[k];
        st.w[i] = w;
    }
    st.z = (t - mu_t) / st.std_t;
    st.p = std::exp(-0.5 * st.z * st.z);
    for (int i = 0; i < 3; ++i) {
        mean[i] = xyz[i] + st.w[i] * st.z;
        for (int k = 0; k < 4; ++k) st.M[4 * i + k] = st.L[4 * i + k] - st.w[i] * st.u[k];
    }
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
            double c = 0;
            for (int k = 0; k < 4; ++k) c += st.M[4 * i + k] * st.M[4 * j + k];
            cov[3 * i + j] = c;
        }
}

// Gradients of one Gaussian's raw parameters from those of mean [3], cov [9] and p, the
// forward's steps taken in reverse (every line names the forward step it inverts):
//   cov = M M^T          gM = (G + G^T) M                     (G = g_cov [3,3])
//   p = exp(-z^2/2)      gz = -g_p p z
//   mean = mu + w z      g_mu = g_mean, gw = g_mean z, gz += g_mean . w
//   M = L_x - w u^T      gL_x = gM, gw -= gM u, gu = -gM^T w
//   w = L_x u            gL_x += gw u^T, gu += L_x^T gw
//   z = (t - mu_t)/std   g_mu_t = -gz / std, g_std = -gz z / std
//   u = l_t / std        gl_t = gu / std, g_std -= (gu . l_t) / std^2
//   std = |l_t|          gl_t += g_std l_t / std           (not when floored)
//   L = R diag(s)        gR = gL diag(s), g_log_s = s * sum_i gL_ik R_ik
//   R = M_l M_r          gM_l = gR M_r^T, gM_r = M_l^T gR
//   M(q) tables          g_a[i^j] += sign_ij gM_l[i,j] (same for b)
//   a = q / |q|          g_q = (g_a - a (a . g_a)) / |q|  (g_a / floor when floored)
inline void slice_one_backward(const Slice4DState& st, const double* g_mean, const double* g_cov,
                               double g_p, double* g_xyz, double& g_mu_t, double* g_ls,
                               double* g_ql, double* g_qr) {
    double gM[12];
    for (int i = 0; i < 3; ++i)
        for (int k = 0; k < 4; ++k) {
            double acc = 0;
            for (int j = 0; j < 3; ++j) acc += (g_cov[3 * i + j] + g_cov[3 * j + i]) * st.M[4 * j + k];
            gM[4 * i + k] = acc;
        }
    double gz = -g_p * st.p * st.z;
    double gw[3];
    for (int i = 0; i < 3; ++i) {
        g_xyz[i] = g_mean[i];
        gz += g_mean[i] * st.w[i];
        double mu = 0;
        for (int k = 0; k < 4; ++k) mu += gM[4 * i + k] * st.u[k];
        gw[i] = g_mean[i] * st.z - mu;
    }
    double gu[4], gL[16];
    for (int k = 0; k < 4; ++k) {
        double acc = 0;
        for (int i = 0; i < 3; ++i) acc += -gM[4 * i + k] * st.w[i] + gw[i] * st.L[4 * i + k];
        gu[k] = acc;
    }
    for (int i = 0; i < 3; ++i)
        for (int k = 0; k < 4; ++k) gL[4 * i + k] = gM[4 * i + k] + gw[i] * st.u[k];
    const double sd = st.std_t;
    g_mu_t = -gz / sd;
    const double* lt = st.L + 12;
    double g_std = -gz * st.z / sd;
    double gu_lt = 0;
    for (int k = 0; k < 4; ++k) gu_lt += gu[k] * lt[k];
    g_std -= gu_lt / (sd * sd);
    const double g_v = st.std_clamped ? 0.0 : g_std / sd;
    for (int k = 0; k < 4; ++k) gL[12 + k] = gu[k] / sd + g_v * lt[k];
    double gR[16];
    for (int k = 0; k < 4; ++k) {
        double gs = 0;
        for (int i = 0; i < 4; ++i) {
            gR[4 * i + k] = gL[4 * i + k] * st.s[k];
            gs += gL[4 * i + k] * st.R[4 * i + k];
        }
        g_ls[k] = gs * st.s[k];
    }
    double ga[4] = {0, 0, 0, 0}, gb[4] = {0, 0, 0, 0};
    for (int i = 0; i < 4; ++i)
        for (int j = 0; j < 4; ++j) {
            double gml = 0, gmr = 0;
            for (int k = 0; k < 4; ++k) {
                gml += gR[4 * i + k] * st.Mr[4 * j + k];  // (gR M_r^T)[i, j]
                gmr += st.Ml[4 * k + i] * gR[4 * k + j];  // (M_l^T gR)[i, j]
            }
            ga[i ^ j] += SLICE_SIGN_L[4 * i + j] * gml;
            gb[i ^ j] += SLICE_SIGN_R[4 * i + j] * gmr;
        }
    auto unnormalize = [](const double* qn, double inv, bool clamped, const double* g, double* out) {
        const double dot = clamped ? 0.0 : qn[0] * g[0] + qn[1] * g[1] + qn[2] * g[2] + qn[3] * g[3];
        for (int i = 0; i < 4; ++i) out[i] = (g[i] - qn[i] * dot) * inv;
    };
    unnormalize(st.a, st.inv_l, st.clamp_l, ga, g_ql);
    unnormalize(st.b, st.inv_r, st.clamp_r, gb, g_qr);
}

// Raw parameters of Gaussian n, in double. xyz rows are xs apart (means4d[:, :3] is a view
// with stride 4), times ts apart; log_scales and quaternions contiguous [N,4].
template <typename scalar_t>
inline void slice_load(const scalar_t* xyz, int64_t xs, const scalar_t* tm, int64_t ts,
                       const scalar_t* ls, const scalar_t* ql, const scalar_t* qr, int64_t n,
                       double* x, double& mu_t, double* l, double* a, double* b) {
    for (int i = 0; i < 3; ++i) x[i] = xyz[n * xs + i];
    mu_t = tm[n * ts];
    for (int i = 0; i < 4; ++i) {
        l[i] = ls[4 * n + i];
        a[i] = ql[4 * n + i];
        b[i] = qr[4 * n + i];
    }
}

// M rows (row m is Gaussian idx[m], or m without idx) -> mean [M,3], cov [M,9], p [M].
template <typename scalar_t>
void slice4d_forward_cpu(const scalar_t* xyz, int64_t xs, const scalar_t* tm, int64_t ts,
                         const scalar_t* ls, const scalar_t* ql, const scalar_t* qr,
                         const int64_t* idx, int64_t M, double t, double min_var,
                         scalar_t* mean, scalar_t* cov, scalar_t* p, int nthr) {
#pragma omp parallel for num_threads(nthr) schedule(static)
    for (int64_t m = 0; m < M; ++m) {
        const int64_t n = idx ? idx[m] : m;
        double x[3], mu_t, l[4], a[4], b[4], mn[3], cv[9];
        slice_load(xyz, xs, tm, ts, ls, ql, qr, n, x, mu_t, l, a, b);
        Slice4DState st;
        slice_one(x, mu_t, l, a, b, t, min_var, st, mn, cv);
        for (int i = 0; i < 3; ++i) mean[3 * m + i] = static_cast<scalar_t>(mn[i]);
        for (int i = 0; i < 9; ++i) cov[9 * m + i] = static_cast<scalar_t>(cv[i]);
        p[m] = static_cast<scalar_t>(st.p);
    }
}

// Gradients written at row n = idx[m] (or m) of g_xyz [.,3], g_t [.], g_ls, g_ql, g_qr
// [.,4] (contiguous); rows not in idx are left as the caller filled them (zeros).
template <typename scalar_t>
void slice4d_backward_cpu(const scalar_t* xyz, int64_t xs, const scalar_t* tm, int64_t ts,
                          const scalar_t* ls, const scalar_t* ql, const scalar_t* qr,
                          const int64_t* idx, int64_t M, double t, double min_var,
                          const scalar_t* gmean, const scalar_t* gcov, const scalar_t* gp,
                          scalar_t* g_xyz, scalar_t* g_t, scalar_t* g_ls, scalar_t* g_ql,
                          scalar_t* g_qr, int nthr) {
#pragma omp parallel for num_threads(nthr) schedule(static)
    for (int64_t m = 0; m < M; ++m) {
        const int64_t n = idx ? idx[m] : m;
        double x[3], mu_t, l[4], a[4], b[4], mn[3], cv[9];
        slice_load(xyz, xs, tm, ts, ls, ql, qr, n, x, mu_t, l, a, b);
        Slice4DState st;
        slice_one(x, mu_t, l, a, b, t, min_var, st, mn, cv);
        double gm[3], gc[9], gx[3], gmu, gl[4], gqa[4], gqb[4];
        for (int i = 0; i < 3; ++i) gm[i] = gmean[3 * m + i];
        for (int i = 0; i < 9; ++i) gc[i] = gcov[9 * m + i];
        slice_one_backward(st, gm, gc, static_cast<double>(gp[m]), gx, gmu, gl, gqa, gqb);
        for (int i = 0; i < 3; ++i) g_xyz[3 * n + i] = static_cast<scalar_t>(gx[i]);
        g_t[n] = static_cast<scalar_t>(gmu);
        for (int i = 0; i < 4; ++i) {
            g_ls[4 * n + i] = static_cast<scalar_t>(gl[i]);
            g_ql[4 * n + i] = static_cast<scalar_t>(gqa[i]);
            g_qr[4 * n + i] = static_cast<scalar_t>(gqb[i]);
        }
    }
}

// keep[n] = 1 where p(t) >= cull: Sigma_tt from the time row of R alone (slicing.time_row:
// row 3 of M_l(a) times M_r(b)), in double; the caller compacts keep into indices. Written
// without a square root, division or the final exp (it runs over every Gaussian each step):
// R's row is bilinear in (q_l, q_r), so with the raw quaternions
//   Sigma_tt = sum_k (row3(M_l(q_l) M_r(q_r))_k s_k)^2 / (|q_l|^2 |q_r|^2)   (floored norms)
// and p(t) >= cull  <=>  (t - mu_t)^2 / 2 <= -log(cull) max(Sigma_tt, min_var).
template <typename scalar_t>
void slice4d_cull_cpu(const scalar_t* tm, int64_t ts, const scalar_t* ls, const scalar_t* ql,
                      const scalar_t* qr, int64_t N, double t, double min_var, double cull,
                      uint8_t* keep, int nthr) {
    const double neg_log_cull = -std::log(cull);
#pragma omp parallel for num_threads(nthr) schedule(static)
    for (int64_t n = 0; n < N; ++n) {
        double a[4], b[4], na = 0, nb = 0;
        for (int i = 0; i < 4; ++i) {
            a[i] = ql[4 * n + i];
            b[i] = qr[4 * n + i];
            na += a[i] * a[i];
            nb += b[i] * b[i];
        }
        na = na < SLICE_QUAT_MIN_NORM2 ? SLICE_QUAT_MIN_NORM2 : na;
        nb = nb < SLICE_QUAT_MIN_NORM2 ? SLICE_QUAT_MIN_NORM2 : nb;
        double var = 0;
        for (int k = 0; k < 4; ++k) {
            double r = 0;
            for (int j = 0; j < 4; ++j)
                r += SLICE_SIGN_L[12 + j] * a[3 ^ j] * SLICE_SIGN_R[4 * j + k] * b[j ^ k];
            var += r * r * std::exp(2.0 * static_cast<double>(ls[4 * n + k]));
        }
        var /= na * nb;
        const double d = t - static_cast<double>(tm[n * ts]);
        const double v = var < min_var ? min_var : var;  // marginal's clamp_min (NaN stays NaN)
        keep[n] = 0.5 * d * d <= neg_log_cull * v ? 1 : 0;  // false for NaN, as p >= cull is
    }
}
