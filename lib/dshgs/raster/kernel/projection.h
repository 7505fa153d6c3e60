// EWA projection and covariance from quaternion and scale, with hand-written backwards.
// Part of cpu_kernel.cpp's one translation unit: included, in order, inside its anonymous
// namespace, after the system headers. Not a standalone header.

template <typename scalar_t>
struct Cam {
    scalar_t R[9], t[3], fx, fy, cx, cy, lxp, lxn, lyp, lyn;
};

template <typename scalar_t>
Cam<scalar_t> load_cam(const scalar_t* vm, const scalar_t* K, int W, int H) {
    Cam<scalar_t> c;
    for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j) c.R[3 * i + j] = vm[4 * i + j];
        c.t[i] = vm[4 * i + 3];
    }
    c.fx = K[0]; c.fy = K[4]; c.cx = K[2]; c.cy = K[5];
    const scalar_t tanx = scalar_t(0.5) * W / c.fx, tany = scalar_t(0.5) * H / c.fy;
    c.lxp = (W - c.cx) / c.fx + scalar_t(0.3) * tanx;
    c.lxn = c.cx / c.fx + scalar_t(0.3) * tanx;
    c.lyp = (H - c.cy) / c.fy + scalar_t(0.3) * tany;
    c.lyn = c.cy / c.fy + scalar_t(0.3) * tany;
    return c;
}

// The projection and covariance maths is written once for a value type V that is a scalar
// (float, double) or 8 float lanes (v8f), so that float32 runs 8 Gaussians per vector and
// float64 one at a time through the same expressions (the same bits for float, lane by
// lane). It is branch-free: every lane computes every step on safe stand-in values, and
// masks (bool or v8i) pick the results, as the PyTorch projection does.
template <typename V> struct Lane { using S = V; using M = bool; };
template <> struct Lane<v8f> { using S = float; using M = v8i; };

inline bool m_and(bool a, bool b) { return a && b; }
inline v8i m_and(v8i a, v8i b) { return a & b; }
inline bool m_or(bool a, bool b) { return a || b; }
inline v8i m_or(v8i a, v8i b) { return a | b; }
inline bool m_not(bool a) { return !a; }
inline v8i m_not(v8i a) { return ~a; }
inline float sel(bool m, float a, float b) { return m ? a : b; }
inline double sel(bool m, double a, double b) { return m ? a : b; }
inline v8f sel(v8i m, v8f a, v8f b) { return select(m, a, b); }
inline bool is_finite(float v) { return std::isfinite(v); }
inline bool is_finite(double v) { return std::isfinite(v); }
inline v8i is_finite(v8f v) {
    return (reinterpret_cast<v8i>(v) & 0x7f800000) != 0x7f800000;  // exponent not all ones
}
template <typename V> inline V bc(typename Lane<V>::S x) { return V{} + x; }  // broadcast
inline float vsqrt(float x) { return std::sqrt(x); }
inline double vsqrt(double x) { return std::sqrt(x); }
#ifdef __AVX__
inline v8f vsqrt(v8f x) { return reinterpret_cast<v8f>(_mm256_sqrt_ps(reinterpret_cast<__m256>(x))); }
#else
inline v8f vsqrt(v8f x) { for (int l = 0; l < LANES; ++l) x[l] = std::sqrt(x[l]); return x; }
#endif

// Everything the forward computes for one (camera, Gaussian) or 8 of them, reused by the
// backward.
template <typename V>
struct ProjState {
    using M = typename Lane<V>::M;
    M in_depth, ok, clamp_x, clamp_y;
    V p[3], Sc[9], rz, tx, ty, J00, J02, J11, J12, Q00, Q01, Q11, a, b, d, Lx, Ly;
};

template <typename V>
ProjState<V> project_one(const Cam<typename Lane<V>::S>& cam, const V* m, const V* cov,
                         typename Lane<V>::S near, typename Lane<V>::S far,
                         typename Lane<V>::S eps2d) {
    using S = typename Lane<V>::S;
    ProjState<V> s;
    const S* R = cam.R;
    auto fin = is_finite(V{});  // all lanes set
    for (int i = 0; i < 3; ++i) {
        s.p[i] = R[3 * i] * m[0] + R[3 * i + 1] * m[1] + R[3 * i + 2] * m[2] + cam.t[i];
        fin = m_and(fin, is_finite(s.p[i]));
    }
    s.in_depth = m_and(fin, m_and(s.p[2] > near, s.p[2] < far));
    V Sm[9];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
            const V v = S(0.5) * (cov[3 * i + j] + cov[3 * j + i]);
            Sm[3 * i + j] = sel(is_finite(v), v, V{});
        }
    // Sc = R S R^T
    V RS[9];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j)
            RS[3 * i + j] = R[3 * i] * Sm[j] + R[3 * i + 1] * Sm[3 + j] + R[3 * i + 2] * Sm[6 + j];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j)
            s.Sc[3 * i + j] = RS[3 * i] * R[3 * j] + RS[3 * i + 1] * R[3 * j + 1] + RS[3 * i + 2] * R[3 * j + 2];
    // outside (near, far) or not finite: stand-in values, never used
    const V x = sel(s.in_depth, s.p[0], V{}), y = sel(s.in_depth, s.p[1], V{});
    const V z = sel(s.in_depth, s.p[2], bc<V>(1));
    s.rz = S(1) / z;
    const V xr = x * s.rz, yr = y * s.rz;
    const auto xhi = xr > cam.lxp, xlo = xr < -cam.lxn, yhi = yr > cam.lyp, ylo = yr < -cam.lyn;
    s.clamp_x = m_or(xhi, xlo);
    s.clamp_y = m_or(yhi, ylo);
    s.Lx = sel(xhi, bc<V>(cam.lxp), sel(xlo, bc<V>(-cam.lxn), V{}));
    s.Ly = sel(yhi, bc<V>(cam.lyp), sel(ylo, bc<V>(-cam.lyn), V{}));
    s.tx = sel(s.clamp_x, z * s.Lx, x);
    s.ty = sel(s.clamp_y, z * s.Ly, y);
    const V rz2 = s.rz * s.rz;
    s.J00 = cam.fx * s.rz; s.J02 = -cam.fx * s.tx * rz2;
    s.J11 = cam.fy * s.rz; s.J12 = -cam.fy * s.ty * rz2;
    const V* C = s.Sc;
    const V c00 = s.J00 * s.J00 * C[0] + S(2) * s.J00 * s.J02 * C[2] + s.J02 * s.J02 * C[8];
    const V c01 = s.J00 * s.J11 * C[1] + s.J00 * s.J12 * C[2] + s.J02 * s.J11 * C[5] + s.J02 * s.J12 * C[8];
    const V c11 = s.J11 * s.J11 * C[4] + S(2) * s.J11 * s.J12 * C[5] + s.J12 * s.J12 * C[8];
    s.a = c00 + eps2d; s.b = c01; s.d = c11 + eps2d;
    const V det = s.a * s.d - s.b * s.b;
    s.ok = m_and(m_and(s.in_depth, is_finite(det)),
                 m_and(det > S(0), m_and(is_finite(s.a), is_finite(s.d))));
    const V det_s = sel(s.ok, det, bc<V>(1));
    s.Q00 = s.d / det_s; s.Q01 = -s.b / det_s; s.Q11 = s.a / det_s;
    s.ok = m_and(s.ok, m_and(is_finite(s.Q00), m_and(is_finite(s.Q01), is_finite(s.Q11))));
    return s;
}

// Gradients of the mean [3] and covariance [9] of one (or 8) Gaussians from those of
// means2d (gu, gv), conics (gcn[3]) and depth (gd), added to gm and gS.
template <typename V>
void project_one_backward(const Cam<typename Lane<V>::S>& cam, const ProjState<V>& s, V gu,
                          V gv, const V* gcn, V gd, V* gm, V* gS) {
    using S = typename Lane<V>::S;
    const S* R = cam.R;
    V gp[3] = {V{}, V{}, V{} + gd};
    {
        const V x = s.p[0], y = s.p[1], rz = s.rz, rz2 = rz * rz;
        gp[0] = sel(s.in_depth, gp[0] + gu * cam.fx * rz, gp[0]);
        gp[1] = sel(s.in_depth, gp[1] + gv * cam.fy * rz, gp[1]);
        gp[2] = sel(s.in_depth, gp[2] - (gu * cam.fx * x + gv * cam.fy * y) * rz2, gp[2]);
    }
    {
        const V ga = gcn[0], gb = gcn[1], gc = gcn[2];
        const V Q00 = s.Q00, Q01 = s.Q01, Q11 = s.Q11;
        // conic = inverse([[a, b], [b, d]])
        const V g_a = -ga * Q00 * Q00 - gb * Q01 * Q00 - gc * Q01 * Q01;
        const V g_d = -ga * Q01 * Q01 - gb * Q01 * Q11 - gc * Q11 * Q11;
        const V g_b = S(-2) * ga * Q00 * Q01 - gb * (Q00 * Q11 + Q01 * Q01) - S(2) * gc * Q11 * Q01;
        // cov2 = J Sc J^T, G = dL/dcov2 as a symmetric matrix
        const V G00 = g_a, G01 = S(0.5) * g_b, G11 = g_d;
        const V J[6] = {s.J00, V{}, s.J02, V{}, s.J11, s.J12};
        // GJ = G J (2x3); dL/dSc = J^T G J; dL/dJ = 2 G J Sc
        V GJ[6];
        for (int j = 0; j < 3; ++j) {
            GJ[j] = G00 * J[j] + G01 * J[3 + j];
            GJ[3 + j] = G01 * J[j] + G11 * J[3 + j];
        }
        V gSc[9];
        for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j) gSc[3 * i + j] = J[i] * GJ[j] + J[3 + i] * GJ[3 + j];
        V gJ[6];
        for (int i = 0; i < 2; ++i)
            for (int j = 0; j < 3; ++j)
                gJ[3 * i + j] = S(2) * (GJ[3 * i] * s.Sc[j] + GJ[3 * i + 1] * s.Sc[3 + j] +
                                        GJ[3 * i + 2] * s.Sc[6 + j]);
        const V rz = s.rz, rz2 = rz * rz, rz3 = rz2 * rz;
        const V g_tx = gJ[2] * (-cam.fx * rz2);
        const V g_ty = gJ[5] * (-cam.fy * rz2);
        V gp2 = gp[2] + (gJ[0] * (-cam.fx * rz2) + gJ[2] * (S(2) * cam.fx * s.tx * rz3) +
                         gJ[4] * (-cam.fy * rz2) + gJ[5] * (S(2) * cam.fy * s.ty * rz3));
        gp2 = sel(s.clamp_x, gp2 + g_tx * s.Lx, gp2);
        const V gp0 = sel(s.clamp_x, gp[0], gp[0] + g_tx);
        gp2 = sel(s.clamp_y, gp2 + g_ty * s.Ly, gp2);
        const V gp1 = sel(s.clamp_y, gp[1], gp[1] + g_ty);
        gp[0] = sel(s.ok, gp0, gp[0]);
        gp[1] = sel(s.ok, gp1, gp[1]);
        gp[2] = sel(s.ok, gp2, gp[2]);
        // dL/dS = R^T gSc R (symmetric)
        V tmp[9];
        for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j)
                tmp[3 * i + j] = gSc[3 * i] * R[j] + gSc[3 * i + 1] * R[3 + j] + gSc[3 * i + 2] * R[6 + j];
        for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j)
                gS[3 * i + j] = sel(s.ok, gS[3 * i + j] + (R[i] * tmp[j] + R[3 + i] * tmp[3 + j] +
                                                           R[6 + i] * tmp[6 + j]),
                                    gS[3 * i + j]);
    }
    for (int j = 0; j < 3; ++j) gm[j] = gm[j] + (R[j] * gp[0] + R[3 + j] * gp[1] + R[6 + j] * gp[2]);
}

// Loads field `off` of records of `stride` values for Gaussians n0.. (cnt of them; the
// other lanes get `pad`), and the reverse.
template <typename V>
inline V load_lanes(const typename Lane<V>::S* p, int64_t stride, int64_t off, int cnt, float pad = 0) {
    if constexpr (std::is_same<V, v8f>::value) {
        V v = splat(pad);
        for (int l = 0; l < cnt; ++l) v[l] = p[l * stride + off];
        return v;
    } else {
        return p[off];
    }
}
template <typename V>
inline void store_lanes(typename Lane<V>::S* p, int64_t stride, int64_t off, int cnt, const V& v) {
    if constexpr (std::is_same<V, v8f>::value) {
        for (int l = 0; l < cnt; ++l) p[l * stride + off] = v[l];
    } else {
        p[off] = v;
    }
}
template <typename V> inline typename Lane<V>::S lane(const V& v, int l) {
    if constexpr (std::is_same<V, v8f>::value) return v[l]; else return v;
}
template <typename M> inline bool lane_m(const M& m, int l) {
    if constexpr (std::is_same<M, v8i>::value) return m[l] != 0; else return m;
}

// means [N,3], covars [N,9], opacities [C,N], cameras -> means2d [C,N,2], conics [C,N,3],
// depths [C,N], radii [C,N,2] (zero-initialised by the caller).
template <typename scalar_t>
void project_forward_cpu(const scalar_t* mp, const scalar_t* cp, const scalar_t* op,
                         const scalar_t* vp, const scalar_t* kp, int64_t C, int64_t N, int W,
                         int H, scalar_t near, scalar_t far, scalar_t eps2d, scalar_t* m2,
                         scalar_t* cn, scalar_t* dp, int32_t* rp, int nthr) {
    using V = typename std::conditional<std::is_same<scalar_t, float>::value, v8f, double>::type;
    constexpr int L = std::is_same<V, v8f>::value ? LANES : 1;
    for (int64_t c = 0; c < C; ++c) {
        const Cam<scalar_t> cam = load_cam<scalar_t>(vp + 16 * c, kp + 9 * c, W, H);
#pragma omp parallel for num_threads(nthr) schedule(static)
        for (int64_t n0 = 0; n0 < N; n0 += L) {
            const int cnt = static_cast<int>(std::min<int64_t>(L, N - n0));
            V m[3], cov[9];
            for (int i = 0; i < 3; ++i) m[i] = load_lanes<V>(mp + 3 * n0, 3, i, cnt);
            for (int i = 0; i < 9; ++i) cov[i] = load_lanes<V>(cp + 9 * n0, 9, i, cnt);
            const ProjState<V> s = project_one<V>(cam, m, cov, near, far, eps2d);
            const int64_t k0 = c * N + n0;
            store_lanes<V>(dp + k0, 1, 0, cnt, s.p[2]);
            const V u = sel(s.in_depth, cam.fx * s.p[0] * s.rz + cam.cx, bc<V>(cam.cx));
            const V v = sel(s.in_depth, cam.fy * s.p[1] * s.rz + cam.cy, bc<V>(cam.cy));
            store_lanes<V>(m2 + 2 * k0, 2, 0, cnt, u);
            store_lanes<V>(m2 + 2 * k0, 2, 1, cnt, v);
            store_lanes<V>(cn + 3 * k0, 3, 0, cnt, sel(s.ok, s.Q00, bc<V>(1)));
            store_lanes<V>(cn + 3 * k0, 3, 1, cnt, sel(s.ok, s.Q01, V{}));
            store_lanes<V>(cn + 3 * k0, 3, 2, cnt, sel(s.ok, s.Q11, bc<V>(1)));
            // The opacity-aware box, in double, lane by lane; the logs first, as a batch of
            // independent calls (one chain per lane would serialise them).
            double log_o[L];
            for (int l = 0; l < cnt; ++l) {
                const double o = op[k0 + l];
                log_o[l] = o >= ALPHA_MIN ? std::log(o / ALPHA_MIN) : 0.0;
            }
            for (int l = 0; l < cnt; ++l) {
                const int64_t k = k0 + l;
                const double o = op[k];
                if (!lane_m(s.ok, l) || !(o >= ALPHA_MIN)) continue;
                const double extend = std::min(3.33, std::sqrt(2.0 * log_o[l]));
                const double rx = std::ceil(extend * std::sqrt(static_cast<double>(lane(s.a, l))));
                const double ry = std::ceil(extend * std::sqrt(static_cast<double>(lane(s.d, l))));
                const double uu = m2[2 * k], vv = m2[2 * k + 1];
                if (!(rx > 0 && ry > 0) || !std::isfinite(uu) || !std::isfinite(vv)) continue;
                if (!(uu + rx > 0 && uu - rx < W && vv + ry > 0 && vv - ry < H)) continue;
                rp[2 * k] = static_cast<int32_t>(std::min(rx, 1073741824.0));
                rp[2 * k + 1] = static_cast<int32_t>(std::min(ry, 1073741824.0));
            }
        }
    }
}

// Gradients of means [N,3] and covars [N,9] (written, not added) from those of means2d
// [C,N,2], conics [C,N,3] and depths [C,N].
template <typename scalar_t>
void project_backward_cpu(const scalar_t* mp, const scalar_t* cp, const scalar_t* vp,
                          const scalar_t* kp, int64_t C, int64_t N, int W, int H,
                          scalar_t near, scalar_t far, scalar_t eps2d, const scalar_t* gm2,
                          const scalar_t* gcn, const scalar_t* gd, scalar_t* gm, scalar_t* gS,
                          int nthr) {
    using V = typename std::conditional<std::is_same<scalar_t, float>::value, v8f, double>::type;
    constexpr int L = std::is_same<V, v8f>::value ? LANES : 1;
    std::vector<Cam<scalar_t>> cams;
    for (int64_t c = 0; c < C; ++c) cams.push_back(load_cam<scalar_t>(vp + 16 * c, kp + 9 * c, W, H));
#pragma omp parallel for num_threads(nthr) schedule(static)
    for (int64_t n0 = 0; n0 < N; n0 += L) {
        const int cnt = static_cast<int>(std::min<int64_t>(L, N - n0));
        V m[3], cov[9], g_m[3] = {}, g_S[9] = {};
        for (int i = 0; i < 3; ++i) m[i] = load_lanes<V>(mp + 3 * n0, 3, i, cnt);
        for (int i = 0; i < 9; ++i) cov[i] = load_lanes<V>(cp + 9 * n0, 9, i, cnt);
        for (int64_t c = 0; c < C; ++c) {
            const int64_t k0 = c * N + n0;
            const ProjState<V> s = project_one<V>(cams[c], m, cov, near, far, eps2d);
            const V gu = load_lanes<V>(gm2 + 2 * k0, 2, 0, cnt), gv = load_lanes<V>(gm2 + 2 * k0, 2, 1, cnt);
            V gc[3];
            for (int i = 0; i < 3; ++i) gc[i] = load_lanes<V>(gcn + 3 * k0, 3, i, cnt);
            project_one_backward<V>(cams[c], s, gu, gv, gc, load_lanes<V>(gd + k0, 1, 0, cnt), g_m, g_S);
        }
        for (int i = 0; i < 3; ++i) store_lanes<V>(gm + 3 * n0, 3, i, cnt, g_m[i]);
        for (int i = 0; i < 9; ++i) store_lanes<V>(gS + 9 * n0, 9, i, cnt, g_S[i]);
    }
}

// Rotation from a quaternion (w, x, y, z) of any norm; norms below 1e-12 count as 1e-12.
template <typename V>
inline void quat_rot(const V* q, V* qn, V& inv_n, typename Lane<V>::M& clamped, V* R) {
    using S = typename Lane<V>::S;
    const V n2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3];
    clamped = m_not(n2 >= S(1e-24));
    inv_n = sel(clamped, bc<V>(S(1e12)), S(1) / vsqrt(sel(clamped, bc<V>(1), n2)));
    for (int i = 0; i < 4; ++i) qn[i] = q[i] * inv_n;
    const V w = qn[0], x = qn[1], y = qn[2], z = qn[3];
    R[0] = S(1) - S(2) * (y * y + z * z); R[1] = S(2) * (x * y - w * z); R[2] = S(2) * (x * z + w * y);
    R[3] = S(2) * (x * y + w * z); R[4] = S(1) - S(2) * (x * x + z * z); R[5] = S(2) * (y * z - w * x);
    R[6] = S(2) * (x * z - w * y); R[7] = S(2) * (y * z + w * x); R[8] = S(1) - S(2) * (x * x + y * y);
}

// quats [N,4] (wxyz, any norm), scales [N,3] -> covars [N,9] = R S S^T R^T.
template <typename scalar_t>
void covar_forward_cpu(const scalar_t* qp, const scalar_t* sp, int64_t N, scalar_t* o, int nthr) {
    using V = typename std::conditional<std::is_same<scalar_t, float>::value, v8f, double>::type;
    constexpr int L = std::is_same<V, v8f>::value ? LANES : 1;
#pragma omp parallel for num_threads(nthr) schedule(static)
    for (int64_t n0 = 0; n0 < N; n0 += L) {
        const int cnt = static_cast<int>(std::min<int64_t>(L, N - n0));
        V q[4], sc[3], qn[4], R[9], inv_n;
        typename Lane<V>::M cl;
        for (int i = 0; i < 4; ++i) q[i] = load_lanes<V>(qp + 4 * n0, 4, i, cnt, 1.0f);
        for (int i = 0; i < 3; ++i) sc[i] = load_lanes<V>(sp + 3 * n0, 3, i, cnt);
        quat_rot<V>(q, qn, inv_n, cl, R);
        V M[9];
        for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j) M[3 * i + j] = R[3 * i + j] * sc[j];
        for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j)
                store_lanes<V>(o + 9 * n0, 9, 3 * i + j, cnt,
                               M[3 * i] * M[3 * j] + M[3 * i + 1] * M[3 * j + 1] + M[3 * i + 2] * M[3 * j + 2]);
    }
}

template <typename scalar_t>
void covar_backward_cpu(const scalar_t* qp, const scalar_t* sp, const scalar_t* g, int64_t N,
                        scalar_t* gqp, scalar_t* gsp, int nthr) {
    using V = typename std::conditional<std::is_same<scalar_t, float>::value, v8f, double>::type;
    using S = scalar_t;
    constexpr int L = std::is_same<V, v8f>::value ? LANES : 1;
#pragma omp parallel for num_threads(nthr) schedule(static)
    for (int64_t n0 = 0; n0 < N; n0 += L) {
        const int cnt = static_cast<int>(std::min<int64_t>(L, N - n0));
        V q[4], s[3], Gs[9], qn[4], R[9], inv_n;
        typename Lane<V>::M cl;
        for (int i = 0; i < 4; ++i) q[i] = load_lanes<V>(qp + 4 * n0, 4, i, cnt, 1.0f);
        for (int i = 0; i < 3; ++i) s[i] = load_lanes<V>(sp + 3 * n0, 3, i, cnt);
        for (int i = 0; i < 9; ++i) Gs[i] = load_lanes<V>(g + 9 * n0, 9, i, cnt);
        quat_rot<V>(q, qn, inv_n, cl, R);
        V G[9];  // symmetric part: Sigma = M M^T, dL/dM = (G + G^T) M
        for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j) G[3 * i + j] = Gs[3 * i + j] + Gs[3 * j + i];
        V M[9], GM[9], GR[9];
        for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j) M[3 * i + j] = R[3 * i + j] * s[j];
        for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j)
                GM[3 * i + j] = G[3 * i] * M[j] + G[3 * i + 1] * M[3 + j] + G[3 * i + 2] * M[6 + j];
        for (int j = 0; j < 3; ++j) {
            store_lanes<V>(gsp + 3 * n0, 3, j, cnt, GM[j] * R[j] + GM[3 + j] * R[3 + j] + GM[6 + j] * R[6 + j]);
            for (int i = 0; i < 3; ++i) GR[3 * i + j] = GM[3 * i + j] * s[j];
        }
        const V w = qn[0], x = qn[1], y = qn[2], z = qn[3];
        V gn[4];
        gn[0] = S(2) * (-z * GR[1] + y * GR[2] + z * GR[3] - x * GR[5] - y * GR[6] + x * GR[7]);
        gn[1] = S(2) * (y * GR[1] + z * GR[2] + y * GR[3] - S(2) * x * GR[4] - w * GR[5] + z * GR[6] + w * GR[7] - S(2) * x * GR[8]);
        gn[2] = S(2) * (S(-2) * y * GR[0] + x * GR[1] + w * GR[2] + x * GR[3] + z * GR[5] - w * GR[6] + z * GR[7] - S(2) * y * GR[8]);
        gn[3] = S(2) * (S(-2) * z * GR[0] - w * GR[1] + x * GR[2] + w * GR[3] - S(2) * z * GR[4] + y * GR[5] + x * GR[6] + y * GR[7]);
        const V dot = qn[0] * gn[0] + qn[1] * gn[1] + qn[2] * gn[2] + qn[3] * gn[3];
        for (int i = 0; i < 4; ++i)
            store_lanes<V>(gqp + 4 * n0, 4, i, cnt, sel(cl, gn[i] * inv_n, (gn[i] - qn[i] * dot) * inv_n));
    }
}
