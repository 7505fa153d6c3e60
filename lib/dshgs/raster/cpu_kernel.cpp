// Tile-based Gaussian compositing on the CPU: forward and exact backward.
//
// The maths is the 3DGS rasteriser's (Kerbl et al. 2023), evaluated against pixel
// centres (x + 0.5, y + 0.5) in COLMAP's pixel convention:
//   power = -0.5 (a dx^2 + c dy^2) - b dx dy,  dx = u - (x + 0.5), dy = v - (y + 0.5)
//   alpha = min(0.99, opacity * exp(power)); skip if power > 0 or alpha < 1/255
//   stop before the first Gaussian that would bring transmittance below 1e-4
//   colour = sum_i c_i alpha_i T_i,  T_i = prod_{j<i} (1 - alpha_j)
// The backward walks each pixel's list back to front, recovering T by division, as
// the 3DGS backward does; it is exact w.r.t. the forward (the 0.99 clamp has zero
// gradient where it is active).
//
// Work is split over tiles (TILE x TILE pixels). Inside a tile the loop is
// Gaussian-major: each Gaussian only visits the pixels of its bounding box that lie in
// the tile, which on a CPU is much cheaper than walking the whole list per pixel.
// Gradients are accumulated per thread and reduced in a fixed order, so results are
// deterministic for a given thread count.
#include <torch/extension.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <numeric>
#include <type_traits>
#include <utility>
#include <vector>

#ifdef _OPENMP
#include <omp.h>
#endif
#ifdef __AVX__
#include <immintrin.h>
#endif

namespace {

constexpr int TILE = 16;
constexpr int TILE_PIX = TILE * TILE;
constexpr double ALPHA_MIN = 1.0 / 255.0;
constexpr double ALPHA_MAX = 0.99;
constexpr double T_MIN = 1e-4;

int num_threads() {
#ifdef _OPENMP
    return std::max(1, at::get_num_threads());
#else
    return 1;
#endif
}

int thread_id() {
#ifdef _OPENMP
    return omp_get_thread_num();
#else
    return 0;
#endif
}

// Pixel index range [lo, hi] whose centres lie in [centre - r, centre + r], clipped to
// [0, size - 1]. Computed in double so that huge or far-away Gaussians cannot overflow.
inline void pixel_range(double centre, double r, int size, int& lo, int& hi) {
    double a = std::ceil(centre - r - 0.5);
    double b = std::floor(centre + r - 0.5);
    a = std::max(a, 0.0);
    b = std::min(b, static_cast<double>(size - 1));
    if (!(a <= b)) {  // also catches NaN
        lo = 1;
        hi = 0;
        return;
    }
    lo = static_cast<int>(a);
    hi = static_cast<int>(b);
}

// exp for the compositing loops. float: Cephes-style range reduction and a degree-6
// polynomial, relative error ~2e-7 (float's own rounding is 6e-8), several times faster
// than libm's expf on this path; double: std::exp. Inputs here are <= 0.
inline float fast_exp(float x) {
    if (x < -87.0f) return 0.0f;
    const float n = std::nearbyint(x * 1.44269504088896341f);
    float r = x - n * 0.693359375f;
    r = r - n * -2.12194440e-4f;
    float p = 1.9875691500E-4f;
    p = p * r + 1.3981999507E-3f;
    p = p * r + 8.3334519073E-3f;
    p = p * r + 4.1665795894E-2f;
    p = p * r + 1.6666665459E-1f;
    p = p * r + 5.0000001201E-1f;
    p = p * r * r + r + 1.0f;
    int32_t bits;
    std::memcpy(&bits, &p, 4);
    bits += static_cast<int32_t>(n) << 23;
    std::memcpy(&p, &bits, 4);
    return p;
}
inline double fast_exp(double x) { return std::exp(x); }

struct Binning {
    std::vector<int64_t> offsets;  // [C * n_tiles + 1]
    std::vector<int32_t> ids;      // [M] camera-local Gaussian index, depth-sorted per tile
};

template <typename scalar_t>
Binning bin_gaussians(const scalar_t* means2d, const int32_t* radii, const scalar_t* depths,
                      int64_t C, int64_t N, int W, int H) {
    const int tiles_x = (W + TILE - 1) / TILE;
    const int tiles_y = (H + TILE - 1) / TILE;
    const int64_t n_tiles = static_cast<int64_t>(tiles_x) * tiles_y;
    Binning out;
    out.offsets.assign(C * n_tiles + 1, 0);
    std::vector<std::vector<int32_t>> orders(C);
    // Depth-sort once per camera; binning in that order leaves every tile list sorted.
    for (int64_t c = 0; c < C; ++c) {
        std::vector<int32_t>& order = orders[c];
        order.reserve(N);
        for (int64_t g = 0; g < N; ++g) {
            const int64_t k = c * N + g;
            if (radii[2 * k] > 0 && radii[2 * k + 1] > 0) order.push_back(static_cast<int32_t>(g));
        }
        // Sort (depth, index) pairs: ties keep index order, as a stable sort would, and
        // sorting plain pairs is several times faster than an indirect comparison.
        const scalar_t* d = depths + c * N;
        std::vector<std::pair<scalar_t, int32_t>> keyed(order.size());
        for (size_t i = 0; i < order.size(); ++i) keyed[i] = {d[order[i]], order[i]};
        std::sort(keyed.begin(), keyed.end());
        for (size_t i = 0; i < order.size(); ++i) order[i] = keyed[i].second;
        int64_t* cnt = out.offsets.data() + 1 + c * n_tiles;
        for (int32_t g : order) {
            const int64_t k = c * N + g;
            int x0, x1, y0, y1;
            pixel_range(means2d[2 * k], radii[2 * k], W, x0, x1);
            pixel_range(means2d[2 * k + 1], radii[2 * k + 1], H, y0, y1);
            if (x0 > x1 || y0 > y1) continue;
            for (int ty = y0 / TILE; ty <= y1 / TILE; ++ty)
                for (int tx = x0 / TILE; tx <= x1 / TILE; ++tx) cnt[ty * tiles_x + tx] += 1;
        }
    }
    for (size_t i = 1; i < out.offsets.size(); ++i) out.offsets[i] += out.offsets[i - 1];
    out.ids.resize(out.offsets.back());
    std::vector<int64_t> pos(out.offsets.begin(), out.offsets.end() - 1);
    for (int64_t c = 0; c < C; ++c) {
        for (int32_t g : orders[c]) {
            const int64_t k = c * N + g;
            int x0, x1, y0, y1;
            pixel_range(means2d[2 * k], radii[2 * k], W, x0, x1);
            pixel_range(means2d[2 * k + 1], radii[2 * k + 1], H, y0, y1);
            if (x0 > x1 || y0 > y1) continue;
            for (int ty = y0 / TILE; ty <= y1 / TILE; ++ty)
                for (int tx = x0 / TILE; tx <= x1 / TILE; ++tx)
                    out.ids[pos[c * n_tiles + ty * tiles_x + tx]++] = g;
        }
    }
    return out;
}

template <typename scalar_t, int DC>
void forward_impl(const scalar_t* means2d, const scalar_t* conics, const scalar_t* colors,
                  const scalar_t* opacities, const int32_t* radii, const int64_t* offsets,
                  const int32_t* ids, int64_t C, int64_t N, int64_t D_rt, int W, int H,
                  scalar_t* render, scalar_t* T_final, int32_t* last_out) {
    const int64_t D = DC > 0 ? DC : D_rt;  // compile-time channel count where known
    const int tiles_x = (W + TILE - 1) / TILE;
    const int tiles_y = (H + TILE - 1) / TILE;
    const int64_t n_tiles = static_cast<int64_t>(tiles_x) * tiles_y;
    const int64_t total = C * n_tiles;
    const int nt = num_threads();
#pragma omp parallel num_threads(nt)
    {
        std::vector<scalar_t> T(TILE_PIX), acc(TILE_PIX * D);
        std::vector<int32_t> last(TILE_PIX);
        std::vector<char> done(TILE_PIX);
#pragma omp for schedule(static, 1)
        for (int64_t t = 0; t < total; ++t) {
            const int64_t c = t / n_tiles;
            const int tile = static_cast<int>(t % n_tiles);
            const int X0 = (tile % tiles_x) * TILE, Y0 = (tile / tiles_x) * TILE;
            const int X1 = std::min(X0 + TILE, W), Y1 = std::min(Y0 + TILE, H);
            const int tw = X1 - X0;
            const int npix = tw * (Y1 - Y0);
            std::fill(T.begin(), T.end(), scalar_t(1));
            std::fill(acc.begin(), acc.end(), scalar_t(0));
            std::fill(last.begin(), last.end(), 0);
            std::fill(done.begin(), done.end(), 0);
            int n_done = 0;
            const int64_t start = offsets[t], end = offsets[t + 1];
            for (int64_t i = start; i < end && n_done < npix; ++i) {
                const int64_t k = c * N + ids[i];
                const scalar_t u = means2d[2 * k], v = means2d[2 * k + 1];
                const scalar_t a = conics[3 * k], b = conics[3 * k + 1], cc = conics[3 * k + 2];
                const scalar_t op = opacities[k];
                const scalar_t* col = colors + k * D;
                int x0, x1, y0, y1;
                pixel_range(u, radii[2 * k], W, x0, x1);
                pixel_range(v, radii[2 * k + 1], H, y0, y1);
                x0 = std::max(x0, X0); x1 = std::min(x1, X1 - 1);
                y0 = std::max(y0, Y0); y1 = std::min(y1, Y1 - 1);
                // alpha < 1/255 <=> power < log(1 / (255 op)); the margin keeps the cheap
                // pre-test strictly conservative, the exact test follows.
                const scalar_t power_lo = std::log(scalar_t(ALPHA_MIN) / op) - scalar_t(1e-3);
                const int32_t j1 = static_cast<int32_t>(i - start + 1);
                for (int y = y0; y <= y1; ++y) {
                    const scalar_t dy = v - (scalar_t(y) + scalar_t(0.5));
                    for (int x = x0; x <= x1; ++x) {
                        const int p = (y - Y0) * tw + (x - X0);
                        if (done[p]) continue;
                        const scalar_t dx = u - (scalar_t(x) + scalar_t(0.5));
                        const scalar_t power =
                            scalar_t(-0.5) * (a * dx * dx + cc * dy * dy) - b * dx * dy;
                        if (power > 0 || power < power_lo) continue;
                        const scalar_t alpha = std::min(scalar_t(ALPHA_MAX), op * fast_exp(power));
                        if (alpha < scalar_t(ALPHA_MIN)) continue;
                        const scalar_t test_T = T[p] * (scalar_t(1) - alpha);
                        if (test_T < scalar_t(T_MIN)) {
                            done[p] = 1;
                            ++n_done;
                            continue;
                        }
                        const scalar_t w = alpha * T[p];
                        scalar_t* ap = acc.data() + p * D;
                        for (int64_t ch = 0; ch < D; ++ch) ap[ch] += w * col[ch];
                        T[p] = test_T;
                        last[p] = j1;
                    }
                }
            }
            for (int y = Y0; y < Y1; ++y) {
                for (int x = X0; x < X1; ++x) {
                    const int p = (y - Y0) * tw + (x - X0);
                    const int64_t q = (c * H + y) * static_cast<int64_t>(W) + x;
                    T_final[q] = T[p];
                    last_out[q] = last[p];
                    for (int64_t ch = 0; ch < D; ++ch) render[q * D + ch] = acc[p * D + ch];
                }
            }
        }
    }
}

template <typename scalar_t, int DC>
void backward_impl(const scalar_t* means2d, const scalar_t* conics, const scalar_t* colors,
                   const scalar_t* opacities, const int32_t* radii, const int64_t* offsets,
                   const int32_t* ids, const scalar_t* T_final, const int32_t* last_in,
                   const scalar_t* g_render, const scalar_t* g_alpha, int64_t C, int64_t N,
                   int64_t D_rt, int W, int H, scalar_t* g_means2d, scalar_t* g_conics,
                   scalar_t* g_colors, scalar_t* g_opac) {
    const int64_t D = DC > 0 ? DC : D_rt;
    const int tiles_x = (W + TILE - 1) / TILE;
    const int tiles_y = (H + TILE - 1) / TILE;
    const int64_t n_tiles = static_cast<int64_t>(tiles_x) * tiles_y;
    const int64_t total = C * n_tiles;
    const int nt = num_threads();
    const int64_t G = 6 + D;  // per Gaussian: mean2d (2), conic (3), opacity (1), colour (D)
    std::vector<scalar_t> buf(static_cast<size_t>(nt) * C * N * G, scalar_t(0));
#pragma omp parallel num_threads(nt)
    {
        std::vector<scalar_t> T(TILE_PIX), Tf(TILE_PIX), acc(TILE_PIX * D), last_col(TILE_PIX * D),
            last_alpha(TILE_PIX), gp(TILE_PIX * D), ga(TILE_PIX);
        std::vector<int32_t> last(TILE_PIX);
        std::vector<scalar_t> loc(G);
        scalar_t* mybuf = buf.data() + static_cast<size_t>(thread_id()) * C * N * G;
#pragma omp for schedule(static, 1)
        for (int64_t t = 0; t < total; ++t) {
            const int64_t c = t / n_tiles;
            const int tile = static_cast<int>(t % n_tiles);
            const int X0 = (tile % tiles_x) * TILE, Y0 = (tile / tiles_x) * TILE;
            const int X1 = std::min(X0 + TILE, W), Y1 = std::min(Y0 + TILE, H);
            const int tw = X1 - X0;
            int32_t max_last = 0;
            for (int y = Y0; y < Y1; ++y) {
                for (int x = X0; x < X1; ++x) {
                    const int p = (y - Y0) * tw + (x - X0);
                    const int64_t q = (c * H + y) * static_cast<int64_t>(W) + x;
                    T[p] = Tf[p] = T_final[q];
                    last[p] = last_in[q];
                    max_last = std::max(max_last, last[p]);
                    last_alpha[p] = 0;
                    ga[p] = g_alpha[q];
                    for (int64_t ch = 0; ch < D; ++ch) {
                        acc[p * D + ch] = 0;
                        last_col[p * D + ch] = 0;
                        gp[p * D + ch] = g_render[q * D + ch];
                    }
                }
            }
            const int64_t start = offsets[t];
            for (int32_t j = max_last - 1; j >= 0; --j) {
                const int64_t g = ids[start + j];
                const int64_t k = c * N + g;
                const scalar_t u = means2d[2 * k], v = means2d[2 * k + 1];
                const scalar_t a = conics[3 * k], b = conics[3 * k + 1], cc = conics[3 * k + 2];
                const scalar_t op = opacities[k];
                const scalar_t* col = colors + k * D;
                int x0, x1, y0, y1;
                pixel_range(u, radii[2 * k], W, x0, x1);
                pixel_range(v, radii[2 * k + 1], H, y0, y1);
                x0 = std::max(x0, X0); x1 = std::min(x1, X1 - 1);
                y0 = std::max(y0, Y0); y1 = std::min(y1, Y1 - 1);
                const scalar_t power_lo = std::log(scalar_t(ALPHA_MIN) / op) - scalar_t(1e-3);
                std::fill(loc.begin(), loc.end(), scalar_t(0));
                bool touched = false;
                for (int y = y0; y <= y1; ++y) {
                    const scalar_t dy = v - (scalar_t(y) + scalar_t(0.5));
                    for (int x = x0; x <= x1; ++x) {
                        const int p = (y - Y0) * tw + (x - X0);
                        if (j >= last[p]) continue;
                        const scalar_t dx = u - (scalar_t(x) + scalar_t(0.5));
                        const scalar_t power =
                            scalar_t(-0.5) * (a * dx * dx + cc * dy * dy) - b * dx * dy;
                        if (power > 0 || power < power_lo) continue;
                        const scalar_t Gv = fast_exp(power);
                        const scalar_t raw = op * Gv;
                        const scalar_t alpha = std::min(scalar_t(ALPHA_MAX), raw);
                        if (alpha < scalar_t(ALPHA_MIN)) continue;
                        touched = true;
                        const scalar_t one_m = scalar_t(1) - alpha;
                        T[p] /= one_m;
                        const scalar_t w = alpha * T[p];
                        scalar_t dL_dalpha = 0;
                        const scalar_t la = last_alpha[p];
                        scalar_t* ap = acc.data() + p * D;
                        scalar_t* lc = last_col.data() + p * D;
                        const scalar_t* gpp = gp.data() + p * D;
                        for (int64_t ch = 0; ch < D; ++ch) {
                            ap[ch] = la * lc[ch] + (scalar_t(1) - la) * ap[ch];
                            lc[ch] = col[ch];
                            dL_dalpha += (col[ch] - ap[ch]) * gpp[ch];
                            loc[6 + ch] += w * gpp[ch];
                        }
                        dL_dalpha *= T[p];
                        dL_dalpha += Tf[p] / one_m * ga[p];
                        last_alpha[p] = alpha;
                        if (raw <= scalar_t(ALPHA_MAX)) {
                            const scalar_t dpow = op * Gv * dL_dalpha;
                            loc[0] -= dpow * (a * dx + b * dy);
                            loc[1] -= dpow * (b * dx + cc * dy);
                            loc[2] -= scalar_t(0.5) * dpow * dx * dx;
                            loc[3] -= dpow * dx * dy;
                            loc[4] -= scalar_t(0.5) * dpow * dy * dy;
                            loc[5] += Gv * dL_dalpha;
                        }
                    }
                }
                if (touched) {
                    scalar_t* dst = mybuf + k * G;
                    for (int64_t e = 0; e < G; ++e) dst[e] += loc[e];
                }
            }
        }
    }
    // Fixed-order reduction over thread buffers.
    const int64_t CN = C * N;
    for (int64_t k = 0; k < CN; ++k) {
        scalar_t s[6] = {0, 0, 0, 0, 0, 0};
        for (int th = 0; th < nt; ++th) {
            const scalar_t* src = buf.data() + (static_cast<size_t>(th) * CN + k) * G;
            for (int e = 0; e < 6; ++e) s[e] += src[e];
            for (int64_t ch = 0; ch < D; ++ch) g_colors[k * D + ch] += src[6 + ch];
        }
        g_means2d[2 * k] = s[0];
        g_means2d[2 * k + 1] = s[1];
        g_conics[3 * k] = s[2];
        g_conics[3 * k + 1] = s[3];
        g_conics[3 * k + 2] = s[4];
        g_opac[k] = s[5];
    }
}

// ---------------------------------------------------------------------------------
// float32 compositing, SIMD over pixels. The same rules and maths as the scalar code
// above, laid out for vector units: a tile's 16 x 16 pixels are 32 vectors of 8 lanes
// (two per row), and for each Gaussian every vector of its box rows is evaluated at
// once, with masks in place of the scalar code's branches (outside the box, power > 0,
// alpha < 1/255, pixel already stopped, the transmittance stop). A vector is skipped
// when none of its lanes can contribute, and the tile stops when all its pixels have.
// Written with GCC/Clang vector extensions, so it compiles to AVX2 under
// -march=native and to narrower units elsewhere.
// ---------------------------------------------------------------------------------
typedef float v8f __attribute__((vector_size(32)));
typedef int32_t v8i __attribute__((vector_size(32)));
constexpr int LANES = 8;
constexpr int VPR = TILE / LANES;            // vectors per tile row
constexpr int TILE_VEC = TILE_PIX / LANES;   // vectors per tile

inline v8f splat(float a) { return v8f{} + a; }
inline v8i splati(int32_t a) { return v8i{} + a; }
inline v8f select(v8i m, v8f a, v8f b) { return m ? a : b; }
inline v8i select(v8i m, v8i a, v8i b) { return m ? a : b; }

inline int lane_bits(v8i m) {
#ifdef __AVX__
    return _mm256_movemask_ps(reinterpret_cast<__m256>(m));
#else
    int bits = 0;
    for (int l = 0; l < LANES; ++l) bits |= (m[l] < 0) << l;
    return bits;
#endif
}
inline bool any(v8i m) { return lane_bits(m) != 0; }

inline float hsum(v8f v) {
    // fixed pairwise order: deterministic and a little more accurate than a chain
    const float s0 = (v[0] + v[4]) + (v[2] + v[6]);
    const float s1 = (v[1] + v[5]) + (v[3] + v[7]);
    return s0 + s1;
}

// The scalar fast_exp's polynomial, lane-wise. Round-to-nearest by the 1.5 * 2^23
// trick. Inputs are clamped to [-16, 0] first: every lane below -5.55 (alpha < 1/255 for
// any opacity <= 1) is masked off by the callers, and the clamp keeps those lanes from
// producing denormals, which cost ~100 cycles each on some CPUs.
inline v8f vexp(v8f x) {
    x = select(x < -16.0f, splat(-16.0f), x);
    x = select(x > 0.0f, splat(0.0f), x);
    const v8f n = (x * 1.44269504088896341f + 12582912.0f) - 12582912.0f;
    v8f r = x - n * 0.693359375f;
    r = r - n * -2.12194440e-4f;
    v8f p = splat(1.9875691500E-4f);
    p = p * r + 1.3981999507E-3f;
    p = p * r + 8.3334519073E-3f;
    p = p * r + 4.1665795894E-2f;
    p = p * r + 1.6666665459E-1f;
    p = p * r + 5.0000001201E-1f;
    p = p * r * r + r + 1.0f;
    const v8i bits = reinterpret_cast<v8i>(p) + (__builtin_convertvector(n, v8i) << 23);
    return reinterpret_cast<v8f>(bits);
}

// Per (camera, Gaussian) constants of the compositing loops, computed once per call
// instead of once per (tile, Gaussian) pair.
struct GRec {
    float u, v, A, B, Cq, op, power_lo;  // power = A dx^2 + B dx dy + Cq dy^2
    int32_t x0, x1, y0, y1;              // pixel box (inclusive), clipped to the image
};

std::vector<GRec> make_records(const float* means2d, const float* conics, const float* opac,
                               const int32_t* radii, int64_t CN, int W, int H, int nt) {
    std::vector<GRec> rec(CN);
#pragma omp parallel for num_threads(nt) schedule(static)
    for (int64_t k = 0; k < CN; ++k) {
        GRec& g = rec[k];
        g.u = means2d[2 * k];
        g.v = means2d[2 * k + 1];
        g.A = -0.5f * conics[3 * k];
        g.B = -conics[3 * k + 1];
        g.Cq = -0.5f * conics[3 * k + 2];
        g.op = opac[k];
        if (!(radii[2 * k] > 0 && radii[2 * k + 1] > 0)) {
            g.x0 = g.y0 = 1;
            g.x1 = g.y1 = 0;
            g.power_lo = 0;
            continue;
        }
        // the scalar code's cheap pre-test bound, same expression
        g.power_lo = std::log(float(ALPHA_MIN) / g.op) - 1e-3f;
        pixel_range(g.u, radii[2 * k], W, g.x0, g.x1);
        pixel_range(g.v, radii[2 * k + 1], H, g.y0, g.y1);
    }
    return rec;
}

// Bit q set for each vector q = 2 * row + half of the tile that the box (tile-relative rows
// ry0..ry1, halves h0..h1) touches.
inline uint32_t box_vectors(int ry0, int ry1, int h0, int h1) {
    static_assert(VPR == 2, "two vectors per tile row");
    const uint64_t rows = ((uint64_t(1) << (2 * (ry1 + 1))) - 1) & ~((uint64_t(1) << (2 * ry0)) - 1);
    const uint32_t halves = h0 != h1 ? 0xFFFFFFFFu : (h0 == 0 ? 0x55555555u : 0xAAAAAAAAu);
    return static_cast<uint32_t>(rows) & halves;
}

struct TileGeom {
    int X0, Y0, X1, Y1;
    v8f px[VPR];  // pixel-centre x of each lane, per half row
    v8i xi[VPR];  // pixel index x of each lane
    TileGeom(int tile, int tiles_x, int W, int H) {
        X0 = (tile % tiles_x) * TILE;
        Y0 = (tile / tiles_x) * TILE;
        X1 = std::min(X0 + TILE, W);
        Y1 = std::min(Y0 + TILE, H);
        for (int h = 0; h < VPR; ++h)
            for (int l = 0; l < LANES; ++l) {
                xi[h][l] = X0 + h * LANES + l;
                px[h][l] = float(X0 + h * LANES + l) + 0.5f;
            }
    }
};

template <int D>
void forward_simd(const float* means2d, const float* conics, const float* colors,
                  const float* opacities, const int32_t* radii, const int64_t* offsets,
                  const int32_t* ids, int64_t C, int64_t N, int W, int H, float* render,
                  float* T_final, int32_t* last_out) {
    const int tiles_x = (W + TILE - 1) / TILE;
    const int tiles_y = (H + TILE - 1) / TILE;
    const int64_t n_tiles = static_cast<int64_t>(tiles_x) * tiles_y;
    const int64_t total = C * n_tiles;
    const int nt = num_threads();
    const std::vector<GRec> rec = make_records(means2d, conics, opacities, radii, C * N, W, H, nt);
#pragma omp parallel num_threads(nt)
    {
        v8f T[TILE_VEC], acc[D][TILE_VEC];
        v8i last[TILE_VEC], done[TILE_VEC];
#pragma omp for schedule(dynamic, 1)
        for (int64_t t = 0; t < total; ++t) {
            const int64_t c = t / n_tiles;
            const TileGeom tg(static_cast<int>(t % n_tiles), tiles_x, W, H);
            const int npix = (tg.X1 - tg.X0) * (tg.Y1 - tg.Y0);
            // Lanes outside the image start "done" (but are not counted in n_done), so
            // that a vector is skipped as soon as its pixels inside the image are done.
            uint32_t vec_done = 0;  // bit q: every lane of vector q is done
            for (int q = 0; q < TILE_VEC; ++q) {
                T[q] = splat(1.0f);
                for (int ch = 0; ch < D; ++ch) acc[ch][q] = splat(0.0f);
                last[q] = splati(0);
                const int y = tg.Y0 + q / VPR;
                done[q] = (tg.xi[q % VPR] >= tg.X1) | splati(y >= tg.Y1 ? -1 : 0);
                if (lane_bits(done[q]) == 0xFF) vec_done |= 1u << q;
            }
            int n_done = 0;
            const int64_t start = offsets[t], end = offsets[t + 1];
            for (int64_t i = start; i < end && n_done < npix; ++i) {
                const int64_t k = c * N + ids[i];
                const GRec& g = rec[k];
                const int x0 = std::max(g.x0, tg.X0), x1 = std::min(g.x1, tg.X1 - 1);
                const int y0 = std::max(g.y0, tg.Y0), y1 = std::min(g.y1, tg.Y1 - 1);
                if (x0 > x1 || y0 > y1) continue;
                const int h0 = (x0 - tg.X0) / LANES, h1 = (x1 - tg.X0) / LANES;
                const v8i inbox[VPR] = {(tg.xi[0] >= x0) & (tg.xi[0] <= x1),
                                        (tg.xi[1] >= x0) & (tg.xi[1] <= x1)};
                const v8i j1 = splati(static_cast<int32_t>(i - start + 1));
                const float* col = colors + k * D;
                uint32_t live = box_vectors(y0 - tg.Y0, y1 - tg.Y0, h0, h1) & ~vec_done;
                for (; live; live &= live - 1) {
                    const int q = __builtin_ctz(live), h = q % VPR;
                    const float dy = g.v - (float(tg.Y0 + q / VPR) + 0.5f);
                    const float rb = g.B * dy, rc = g.Cq * dy * dy;
                    {
                        const v8f dx = g.u - tg.px[h];
                        const v8f power = (g.A * dx + rb) * dx + rc;
                        v8i ok = ~done[q] & inbox[h] & (power <= 0.0f) & (power >= g.power_lo);
                        if (!any(ok)) continue;
                        v8f alpha = g.op * vexp(power);
                        alpha = select(alpha > float(ALPHA_MAX), splat(float(ALPHA_MAX)), alpha);
                        ok &= alpha >= float(ALPHA_MIN);
                        const v8f Tq = T[q];
                        const v8f test_T = Tq * (1.0f - alpha);
                        const v8i stop = ok & (test_T < float(T_MIN));
                        const v8i add = ok & ~stop;
                        // branch-free: a stop is rare and unpredictable
                        done[q] |= stop;
                        n_done += __builtin_popcount(lane_bits(stop));
                        vec_done |= uint32_t(lane_bits(done[q]) == 0xFF) << q;
                        const v8f w = select(add, alpha * Tq, splat(0.0f));
                        for (int ch = 0; ch < D; ++ch) acc[ch][q] += w * col[ch];
                        T[q] = select(add, test_T, Tq);
                        last[q] = select(add, j1, last[q]);
                    }
                }
            }
            for (int y = tg.Y0; y < tg.Y1; ++y) {
                for (int x = tg.X0; x < tg.X1; ++x) {
                    const int q = (y - tg.Y0) * VPR + (x - tg.X0) / LANES, l = (x - tg.X0) % LANES;
                    const int64_t o = (c * H + y) * static_cast<int64_t>(W) + x;
                    T_final[o] = T[q][l];
                    last_out[o] = last[q][l];
                    for (int ch = 0; ch < D; ++ch) render[o * D + ch] = acc[ch][q][l];
                }
            }
        }
    }
}

template <int D>
void backward_simd(const float* means2d, const float* conics, const float* colors,
                   const float* opacities, const int32_t* radii, const int64_t* offsets,
                   const int32_t* ids, const float* T_final, const int32_t* last_in,
                   const float* g_render, const float* g_alpha, int64_t C, int64_t N, int W,
                   int H, float* g_means2d, float* g_conics, float* g_colors, float* g_opac) {
    const int tiles_x = (W + TILE - 1) / TILE;
    const int tiles_y = (H + TILE - 1) / TILE;
    const int64_t n_tiles = static_cast<int64_t>(tiles_x) * tiles_y;
    const int64_t total = C * n_tiles;
    const int nt = num_threads();
    constexpr int G = 6 + D;  // per Gaussian: mean2d (2), conic (3), opacity (1), colour (D)
    const int64_t CN = C * N;
    const std::vector<GRec> rec = make_records(means2d, conics, opacities, radii, CN, W, H, nt);
    std::vector<float> buf(static_cast<size_t>(nt) * CN * G, 0.0f);
#pragma omp parallel num_threads(nt)
    {
        v8f T[TILE_VEC], Tf[TILE_VEC], ga[TILE_VEC], la[TILE_VEC];
        v8f acc[D][TILE_VEC], lc[D][TILE_VEC], gp[D][TILE_VEC];
        v8i last[TILE_VEC];
        float* mybuf = buf.data() + static_cast<size_t>(thread_id()) * CN * G;
#pragma omp for schedule(dynamic, 1)
        for (int64_t t = 0; t < total; ++t) {
            const int64_t c = t / n_tiles;
            const TileGeom tg(static_cast<int>(t % n_tiles), tiles_x, W, H);
            for (int q = 0; q < TILE_VEC; ++q) {
                T[q] = Tf[q] = splat(1.0f);
                ga[q] = la[q] = splat(0.0f);
                last[q] = splati(0);  // lanes outside the image never take part
                for (int ch = 0; ch < D; ++ch) acc[ch][q] = lc[ch][q] = gp[ch][q] = splat(0.0f);
            }
            int32_t max_last = 0;
            for (int y = tg.Y0; y < tg.Y1; ++y) {
                for (int x = tg.X0; x < tg.X1; ++x) {
                    const int q = (y - tg.Y0) * VPR + (x - tg.X0) / LANES, l = (x - tg.X0) % LANES;
                    const int64_t o = (c * H + y) * static_cast<int64_t>(W) + x;
                    T[q][l] = Tf[q][l] = T_final[o];
                    last[q][l] = last_in[o];
                    max_last = std::max(max_last, last_in[o]);
                    ga[q][l] = g_alpha[o];
                    for (int ch = 0; ch < D; ++ch) gp[ch][q][l] = g_render[o * D + ch];
                }
            }
            // A vector joins the walk once j falls below the largest `last` of its lanes.
            int32_t vmax[TILE_VEC], order[TILE_VEC];
            for (int q = 0; q < TILE_VEC; ++q) {
                vmax[q] = 0;
                for (int l = 0; l < LANES; ++l) vmax[q] = std::max(vmax[q], last[q][l]);
                order[q] = q;
            }
            std::sort(order, order + TILE_VEC, [&](int p, int r) { return vmax[p] > vmax[r]; });
            uint32_t joined = 0;
            int n_joined = 0;
            const int64_t start = offsets[t];
            for (int32_t j = max_last - 1; j >= 0; --j) {
                while (n_joined < TILE_VEC && vmax[order[n_joined]] > j)
                    joined |= 1u << order[n_joined++];
                const int64_t k = c * N + ids[start + j];
                const GRec& g = rec[k];
                const int x0 = std::max(g.x0, tg.X0), x1 = std::min(g.x1, tg.X1 - 1);
                const int y0 = std::max(g.y0, tg.Y0), y1 = std::min(g.y1, tg.Y1 - 1);
                if (x0 > x1 || y0 > y1) continue;
                const int h0 = (x0 - tg.X0) / LANES, h1 = (x1 - tg.X0) / LANES;
                const v8i inbox[VPR] = {(tg.xi[0] >= x0) & (tg.xi[0] <= x1),
                                        (tg.xi[1] >= x0) & (tg.xi[1] <= x1)};
                const v8i vj = splati(j);
                const float a = -2.0f * g.A, b = -g.B, cc = -2.0f * g.Cq;
                float col[D];
                for (int ch = 0; ch < D; ++ch) col[ch] = colors[k * D + ch];
                v8f s_u{}, s_v{}, s_a{}, s_b{}, s_c{}, s_o{}, s_col[D];
                for (int ch = 0; ch < D; ++ch) s_col[ch] = splat(0.0f);
                bool touched = false;
                uint32_t live = box_vectors(y0 - tg.Y0, y1 - tg.Y0, h0, h1) & joined;
                for (; live; live &= live - 1) {
                    const int q = __builtin_ctz(live), h = q % VPR;
                    const float dy = g.v - (float(tg.Y0 + q / VPR) + 0.5f);
                    const float rb = g.B * dy, rc = g.Cq * dy * dy;
                    {
                        const v8f dx = g.u - tg.px[h];
                        const v8f power = (g.A * dx + rb) * dx + rc;
                        v8i ok = (vj < last[q]) & inbox[h] & (power <= 0.0f) & (power >= g.power_lo);
                        if (!any(ok)) continue;
                        const v8f Gv = vexp(power);
                        const v8f raw = g.op * Gv;
                        const v8f alpha =
                            select(raw > float(ALPHA_MAX), splat(float(ALPHA_MAX)), raw);
                        ok &= alpha >= float(ALPHA_MIN);
                        if (!any(ok)) continue;
                        touched = true;
                        const v8f inv_one_m = 1.0f / (1.0f - alpha);  // one division, used twice
                        const v8f Tn = select(ok, T[q] * inv_one_m, T[q]);
                        T[q] = Tn;
                        const v8f w = alpha * Tn;
                        const v8f lq = la[q];
                        v8f dL = splat(0.0f);
                        for (int ch = 0; ch < D; ++ch) {
                            const v8f an = lq * lc[ch][q] + (1.0f - lq) * acc[ch][q];
                            acc[ch][q] = select(ok, an, acc[ch][q]);
                            lc[ch][q] = select(ok, splat(col[ch]), lc[ch][q]);
                            dL += (col[ch] - an) * gp[ch][q];
                            s_col[ch] += select(ok, w * gp[ch][q], splat(0.0f));
                        }
                        dL = dL * Tn + Tf[q] * inv_one_m * ga[q];
                        la[q] = select(ok, alpha, lq);
                        const v8i m2 = ok & (raw <= float(ALPHA_MAX));
                        const v8f dpow = select(m2, g.op * Gv * dL, splat(0.0f));
                        s_u -= dpow * (a * dx + b * dy);
                        s_v -= dpow * (b * dx + cc * dy);
                        s_a -= 0.5f * dpow * dx * dx;
                        s_b -= dpow * dx * dy;
                        s_c -= 0.5f * dpow * (dy * dy);
                        s_o += select(m2, Gv * dL, splat(0.0f));
                    }
                }
                if (touched) {
                    float* dst = mybuf + k * G;
                    dst[0] += hsum(s_u);
                    dst[1] += hsum(s_v);
                    dst[2] += hsum(s_a);
                    dst[3] += hsum(s_b);
                    dst[4] += hsum(s_c);
                    dst[5] += hsum(s_o);
                    for (int ch = 0; ch < D; ++ch) dst[6 + ch] += hsum(s_col[ch]);
                }
            }
        }
    }
    // Fixed-order reduction over thread buffers.
    for (int64_t k = 0; k < CN; ++k) {
        float s[G] = {};
        for (int th = 0; th < nt; ++th) {
            const float* src = buf.data() + (static_cast<size_t>(th) * CN + k) * G;
            for (int e = 0; e < G; ++e) s[e] += src[e];
        }
        g_means2d[2 * k] = s[0];
        g_means2d[2 * k + 1] = s[1];
        g_conics[3 * k] = s[2];
        g_conics[3 * k + 1] = s[3];
        g_conics[3 * k + 2] = s[4];
        g_opac[k] = s[5];
        for (int ch = 0; ch < D; ++ch) g_colors[k * D + ch] = s[6 + ch];
    }
}

void check_inputs(const torch::Tensor& means2d, const torch::Tensor& conics,
                  const torch::Tensor& colors, const torch::Tensor& opacities,
                  const torch::Tensor& radii) {
    TORCH_CHECK(means2d.device().is_cpu(), "cpu kernel needs CPU tensors");
    TORCH_CHECK(means2d.dim() == 3 && means2d.size(2) == 2, "means2d must be [C,N,2]");
    TORCH_CHECK(conics.dim() == 3 && conics.size(2) == 3, "conics must be [C,N,3]");
    TORCH_CHECK(colors.dim() == 3, "colors must be [C,N,D]");
    TORCH_CHECK(opacities.dim() == 2, "opacities must be [C,N]");
    TORCH_CHECK(radii.dim() == 3 && radii.size(2) == 2 && radii.scalar_type() == torch::kInt32,
                "radii must be int32 [C,N,2]");
    for (const auto* t : {&means2d, &conics, &colors, &opacities, &radii})
        TORCH_CHECK(t->is_contiguous(), "inputs must be contiguous");
    TORCH_CHECK(conics.scalar_type() == means2d.scalar_type() &&
                    colors.scalar_type() == means2d.scalar_type() &&
                    opacities.scalar_type() == means2d.scalar_type(),
                "means2d, conics, colors, opacities must share one dtype");
}

}  // namespace

// Returns render [C,H,W,D], T_final [C,H,W], last [C,H,W] int32 (1 + index in the tile
// list of the last Gaussian that contributed), tile_offsets [C*n_tiles+1] int64,
// flat_ids [M] int32.
std::vector<torch::Tensor> forward(torch::Tensor means2d, torch::Tensor conics,
                                   torch::Tensor colors, torch::Tensor opacities,
                                   torch::Tensor radii, torch::Tensor depths, int64_t width,
                                   int64_t height) {
    check_inputs(means2d, conics, colors, opacities, radii);
    TORCH_CHECK(depths.is_contiguous() && depths.dim() == 2, "depths must be contiguous [C,N]");
    const int64_t C = means2d.size(0), N = means2d.size(1), D = colors.size(2);
    const int W = static_cast<int>(width), H = static_cast<int>(height);
    auto opts = means2d.options();
    auto render = torch::zeros({C, H, W, D}, opts);
    auto T_final = torch::ones({C, H, W}, opts);
    auto last = torch::zeros({C, H, W}, opts.dtype(torch::kInt32));
    torch::Tensor offsets, flat_ids;
    AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "dshgs_raster_forward", [&] {
        Binning bins = bin_gaussians<scalar_t>(means2d.data_ptr<scalar_t>(),
                                               radii.data_ptr<int32_t>(),
                                               depths.data_ptr<scalar_t>(), C, N, W, H);
        offsets = torch::from_blob(bins.offsets.data(), {(int64_t)bins.offsets.size()},
                                   torch::kInt64).clone();
        flat_ids = torch::from_blob(bins.ids.data(), {(int64_t)bins.ids.size()}, torch::kInt32)
                       .clone();
        if constexpr (std::is_same<scalar_t, float>::value) {
            auto simd = [&](auto dc) {
                forward_simd<decltype(dc)::value>(
                    means2d.data_ptr<float>(), conics.data_ptr<float>(), colors.data_ptr<float>(),
                    opacities.data_ptr<float>(), radii.data_ptr<int32_t>(),
                    offsets.data_ptr<int64_t>(), flat_ids.data_ptr<int32_t>(), C, N, W, H,
                    render.data_ptr<float>(), T_final.data_ptr<float>(), last.data_ptr<int32_t>());
            };
            if (D == 3) return simd(std::integral_constant<int, 3>());
            if (D == 4) return simd(std::integral_constant<int, 4>());
            if (D == 1) return simd(std::integral_constant<int, 1>());
            if (D == 5) return simd(std::integral_constant<int, 5>());
        }
        auto run = [&](auto dc) {
            forward_impl<scalar_t, decltype(dc)::value>(
                means2d.data_ptr<scalar_t>(), conics.data_ptr<scalar_t>(),
                colors.data_ptr<scalar_t>(), opacities.data_ptr<scalar_t>(),
                radii.data_ptr<int32_t>(), offsets.data_ptr<int64_t>(),
                flat_ids.data_ptr<int32_t>(), C, N, D, W, H, render.data_ptr<scalar_t>(),
                T_final.data_ptr<scalar_t>(), last.data_ptr<int32_t>());
        };
        if (D == 3) run(std::integral_constant<int, 3>());
        else if (D == 4) run(std::integral_constant<int, 4>());
        else if (D == 1) run(std::integral_constant<int, 1>());
        else run(std::integral_constant<int, 0>());
    });
    return {render, T_final, last, offsets, flat_ids};
}

// Returns grads of means2d [C,N,2], conics [C,N,3], colors [C,N,D], opacities [C,N].
std::vector<torch::Tensor> backward(torch::Tensor means2d, torch::Tensor conics,
                                    torch::Tensor colors, torch::Tensor opacities,
                                    torch::Tensor radii, torch::Tensor offsets,
                                    torch::Tensor flat_ids, torch::Tensor T_final,
                                    torch::Tensor last, torch::Tensor g_render,
                                    torch::Tensor g_alpha, int64_t width, int64_t height) {
    check_inputs(means2d, conics, colors, opacities, radii);
    const int64_t C = means2d.size(0), N = means2d.size(1), D = colors.size(2);
    const int W = static_cast<int>(width), H = static_cast<int>(height);
    g_render = g_render.contiguous();
    g_alpha = g_alpha.contiguous();
    auto gm = torch::zeros_like(means2d);
    auto gc = torch::zeros_like(conics);
    auto gcol = torch::zeros_like(colors);
    auto go = torch::zeros_like(opacities);
    AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "dshgs_raster_backward", [&] {
        if constexpr (std::is_same<scalar_t, float>::value) {
            auto simd = [&](auto dc) {
                backward_simd<decltype(dc)::value>(
                    means2d.data_ptr<float>(), conics.data_ptr<float>(), colors.data_ptr<float>(),
                    opacities.data_ptr<float>(), radii.data_ptr<int32_t>(),
                    offsets.data_ptr<int64_t>(), flat_ids.data_ptr<int32_t>(),
                    T_final.data_ptr<float>(), last.data_ptr<int32_t>(),
                    g_render.data_ptr<float>(), g_alpha.data_ptr<float>(), C, N, W, H,
                    gm.data_ptr<float>(), gc.data_ptr<float>(), gcol.data_ptr<float>(),
                    go.data_ptr<float>());
            };
            if (D == 3) return simd(std::integral_constant<int, 3>());
            if (D == 4) return simd(std::integral_constant<int, 4>());
            if (D == 1) return simd(std::integral_constant<int, 1>());
            if (D == 5) return simd(std::integral_constant<int, 5>());
        }
        auto run = [&](auto dc) {
            backward_impl<scalar_t, decltype(dc)::value>(
                means2d.data_ptr<scalar_t>(), conics.data_ptr<scalar_t>(),
                colors.data_ptr<scalar_t>(), opacities.data_ptr<scalar_t>(),
                radii.data_ptr<int32_t>(), offsets.data_ptr<int64_t>(),
                flat_ids.data_ptr<int32_t>(), T_final.data_ptr<scalar_t>(),
                last.data_ptr<int32_t>(), g_render.data_ptr<scalar_t>(),
                g_alpha.data_ptr<scalar_t>(), C, N, D, W, H, gm.data_ptr<scalar_t>(),
                gc.data_ptr<scalar_t>(), gcol.data_ptr<scalar_t>(), go.data_ptr<scalar_t>());
        };
        if (D == 3) run(std::integral_constant<int, 3>());
        else if (D == 4) run(std::integral_constant<int, 4>());
        else if (D == 1) run(std::integral_constant<int, 1>());
        else run(std::integral_constant<int, 0>());
    });
    return {gm, gc, gcol, go};
}


// ---------------------------------------------------------------------------------
// Projection (gsplat's fully_fused_projection, pinhole) and covariance from
// quaternion/scale, each with a hand-written backward. Same maths as projection.py.
// ---------------------------------------------------------------------------------
namespace {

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

// Everything the forward computes for one (camera, Gaussian), reused by the backward.
template <typename scalar_t>
struct ProjState {
    bool in_depth = false, ok = false;
    scalar_t p[3], S[9], Sc[9], rz, tx, ty, J00, J02, J11, J12, Q00, Q01, Q11, a, b, d;
    bool clamp_x = false, clamp_y = false;
    scalar_t Lx = 0, Ly = 0;
};

template <typename scalar_t>
inline bool finite(scalar_t v) { return std::isfinite(static_cast<double>(v)); }

template <typename scalar_t>
ProjState<scalar_t> project_one(const Cam<scalar_t>& cam, const scalar_t* m, const scalar_t* cov,
                                scalar_t near, scalar_t far, scalar_t eps2d) {
    ProjState<scalar_t> s;
    const scalar_t* R = cam.R;
    bool fin = true;
    for (int i = 0; i < 3; ++i) {
        s.p[i] = R[3 * i] * m[0] + R[3 * i + 1] * m[1] + R[3 * i + 2] * m[2] + cam.t[i];
        fin = fin && finite(s.p[i]);
    }
    s.in_depth = fin && s.p[2] > near && s.p[2] < far;
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
            scalar_t v = scalar_t(0.5) * (cov[3 * i + j] + cov[3 * j + i]);
            s.S[3 * i + j] = finite(v) ? v : scalar_t(0);
        }
    if (!s.in_depth) return s;
    // Sc = R S R^T
    scalar_t RS[9];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j)
            RS[3 * i + j] = R[3 * i] * s.S[j] + R[3 * i + 1] * s.S[3 + j] + R[3 * i + 2] * s.S[6 + j];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j)
            s.Sc[3 * i + j] = RS[3 * i] * R[3 * j] + RS[3 * i + 1] * R[3 * j + 1] + RS[3 * i + 2] * R[3 * j + 2];
    const scalar_t x = s.p[0], y = s.p[1], z = s.p[2];
    s.rz = scalar_t(1) / z;
    scalar_t xr = x * s.rz, yr = y * s.rz;
    if (xr > cam.lxp) { s.clamp_x = true; s.Lx = cam.lxp; }
    else if (xr < -cam.lxn) { s.clamp_x = true; s.Lx = -cam.lxn; }
    if (yr > cam.lyp) { s.clamp_y = true; s.Ly = cam.lyp; }
    else if (yr < -cam.lyn) { s.clamp_y = true; s.Ly = -cam.lyn; }
    s.tx = s.clamp_x ? z * s.Lx : x;
    s.ty = s.clamp_y ? z * s.Ly : y;
    const scalar_t rz2 = s.rz * s.rz;
    s.J00 = cam.fx * s.rz; s.J02 = -cam.fx * s.tx * rz2;
    s.J11 = cam.fy * s.rz; s.J12 = -cam.fy * s.ty * rz2;
    const scalar_t* C = s.Sc;
    const scalar_t c00 = s.J00 * s.J00 * C[0] + 2 * s.J00 * s.J02 * C[2] + s.J02 * s.J02 * C[8];
    const scalar_t c01 = s.J00 * s.J11 * C[1] + s.J00 * s.J12 * C[2] + s.J02 * s.J11 * C[5] + s.J02 * s.J12 * C[8];
    const scalar_t c11 = s.J11 * s.J11 * C[4] + 2 * s.J11 * s.J12 * C[5] + s.J12 * s.J12 * C[8];
    s.a = c00 + eps2d; s.b = c01; s.d = c11 + eps2d;
    const scalar_t det = s.a * s.d - s.b * s.b;
    s.ok = finite(det) && det > 0 && finite(s.a) && finite(s.d);
    if (s.ok) {
        s.Q00 = s.d / det; s.Q01 = -s.b / det; s.Q11 = s.a / det;
        s.ok = finite(s.Q00) && finite(s.Q01) && finite(s.Q11);
    }
    return s;
}

}  // namespace

// means [N,3], covars [N,3,3], opacities [C,N], viewmats [C,4,4], Ks [C,3,3] ->
// means2d [C,N,2], conics [C,N,3], depths [C,N], radii [C,N,2] int32.
std::vector<torch::Tensor> project_forward(torch::Tensor means, torch::Tensor covars,
                                           torch::Tensor opacities, torch::Tensor viewmats,
                                           torch::Tensor Ks, int64_t width, int64_t height,
                                           double near, double far, double eps2d) {
    const int nthr = num_threads();
    const int64_t N = means.size(0), C = viewmats.size(0);
    const int W = static_cast<int>(width), H = static_cast<int>(height);
    auto opts = means.options();
    auto means2d = torch::empty({C, N, 2}, opts);
    auto conics = torch::empty({C, N, 3}, opts);
    auto depths = torch::empty({C, N}, opts);
    auto radii = torch::zeros({C, N, 2}, opts.dtype(torch::kInt32));
    AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "dshgs_project_forward", [&] {
        const scalar_t* mp = means.data_ptr<scalar_t>();
        const scalar_t* cp = covars.data_ptr<scalar_t>();
        const scalar_t* op = opacities.data_ptr<scalar_t>();
        const scalar_t* vp = viewmats.data_ptr<scalar_t>();
        const scalar_t* kp = Ks.data_ptr<scalar_t>();
        scalar_t* m2 = means2d.data_ptr<scalar_t>();
        scalar_t* cn = conics.data_ptr<scalar_t>();
        scalar_t* dp = depths.data_ptr<scalar_t>();
        int32_t* rp = radii.data_ptr<int32_t>();
        for (int64_t c = 0; c < C; ++c) {
            const Cam<scalar_t> cam = load_cam<scalar_t>(vp + 16 * c, kp + 9 * c, W, H);
_Pragma("omp parallel for num_threads(nthr) schedule(static)")
            for (int64_t n = 0; n < N; ++n) {
                const int64_t k = c * N + n;
                auto s = project_one<scalar_t>(cam, mp + 3 * n, cp + 9 * n, near, far, eps2d);
                dp[k] = s.p[2];
                if (s.in_depth) {
                    m2[2 * k] = cam.fx * s.p[0] * s.rz + cam.cx;
                    m2[2 * k + 1] = cam.fy * s.p[1] * s.rz + cam.cy;
                } else {
                    m2[2 * k] = cam.cx;
                    m2[2 * k + 1] = cam.cy;
                }
                if (s.ok) {
                    cn[3 * k] = s.Q00; cn[3 * k + 1] = s.Q01; cn[3 * k + 2] = s.Q11;
                } else {
                    cn[3 * k] = 1; cn[3 * k + 1] = 0; cn[3 * k + 2] = 1;
                }
                const double o = op[k];
                if (!s.ok || !(o >= ALPHA_MIN)) continue;
                const double extend = std::min(3.33, std::sqrt(2.0 * std::log(o / ALPHA_MIN)));
                const double rx = std::ceil(extend * std::sqrt(static_cast<double>(s.a)));
                const double ry = std::ceil(extend * std::sqrt(static_cast<double>(s.d)));
                const double u = m2[2 * k], v = m2[2 * k + 1];
                if (!(rx > 0 && ry > 0) || !std::isfinite(u) || !std::isfinite(v)) continue;
                if (!(u + rx > 0 && u - rx < W && v + ry > 0 && v - ry < H)) continue;
                rp[2 * k] = static_cast<int32_t>(std::min(rx, 1073741824.0));
                rp[2 * k + 1] = static_cast<int32_t>(std::min(ry, 1073741824.0));
            }
        }
    });
    return {means2d, conics, depths, radii};
}

// Gradients of means [N,3] and covars [N,3,3] given those of means2d, conics, depths.
std::vector<torch::Tensor> project_backward(torch::Tensor means, torch::Tensor covars,
                                            torch::Tensor viewmats, torch::Tensor Ks,
                                            int64_t width, int64_t height, double near,
                                            double far, double eps2d, torch::Tensor g_means2d,
                                            torch::Tensor g_conics, torch::Tensor g_depths) {
    const int nthr = num_threads();
    const int64_t N = means.size(0), C = viewmats.size(0);
    const int W = static_cast<int>(width), H = static_cast<int>(height);
    auto g_means = torch::zeros_like(means);
    auto g_covars = torch::zeros_like(covars);
    g_means2d = g_means2d.contiguous();
    g_conics = g_conics.contiguous();
    g_depths = g_depths.contiguous();
    AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "dshgs_project_backward", [&] {
        const scalar_t* mp = means.data_ptr<scalar_t>();
        const scalar_t* cp = covars.data_ptr<scalar_t>();
        const scalar_t* vp = viewmats.data_ptr<scalar_t>();
        const scalar_t* kp = Ks.data_ptr<scalar_t>();
        const scalar_t* gm2 = g_means2d.data_ptr<scalar_t>();
        const scalar_t* gcn = g_conics.data_ptr<scalar_t>();
        const scalar_t* gd = g_depths.data_ptr<scalar_t>();
        scalar_t* gm = g_means.data_ptr<scalar_t>();
        scalar_t* gS = g_covars.data_ptr<scalar_t>();
        std::vector<Cam<scalar_t>> cams;
        for (int64_t c = 0; c < C; ++c) cams.push_back(load_cam<scalar_t>(vp + 16 * c, kp + 9 * c, W, H));
_Pragma("omp parallel for num_threads(nthr) schedule(static)")
        for (int64_t n = 0; n < N; ++n) {
            for (int64_t c = 0; c < C; ++c) {
                const int64_t k = c * N + n;
                const Cam<scalar_t>& cam = cams[c];
                auto s = project_one<scalar_t>(cam, mp + 3 * n, cp + 9 * n, near, far, eps2d);
                const scalar_t* R = cam.R;
                scalar_t gp[3] = {0, 0, gd[k]};
                if (s.in_depth) {
                    const scalar_t x = s.p[0], y = s.p[1], rz = s.rz, rz2 = rz * rz;
                    const scalar_t gu = gm2[2 * k], gv = gm2[2 * k + 1];
                    gp[0] += gu * cam.fx * rz;
                    gp[1] += gv * cam.fy * rz;
                    gp[2] -= (gu * cam.fx * x + gv * cam.fy * y) * rz2;
                }
                if (s.ok) {
                    const scalar_t ga = gcn[3 * k], gb = gcn[3 * k + 1], gc = gcn[3 * k + 2];
                    const scalar_t Q00 = s.Q00, Q01 = s.Q01, Q11 = s.Q11;
                    // conic = inverse([[a, b], [b, d]])
                    const scalar_t g_a = -ga * Q00 * Q00 - gb * Q01 * Q00 - gc * Q01 * Q01;
                    const scalar_t g_d = -ga * Q01 * Q01 - gb * Q01 * Q11 - gc * Q11 * Q11;
                    const scalar_t g_b = -2 * ga * Q00 * Q01 - gb * (Q00 * Q11 + Q01 * Q01) -
                                         2 * gc * Q11 * Q01;
                    // cov2 = J Sc J^T, G = dL/dcov2 as a symmetric matrix
                    const scalar_t G00 = g_a, G01 = scalar_t(0.5) * g_b, G11 = g_d;
                    const scalar_t J[6] = {s.J00, 0, s.J02, 0, s.J11, s.J12};
                    // GJ = G J (2x3); dL/dSc = J^T G J; dL/dJ = 2 G J Sc
                    scalar_t GJ[6];
                    for (int j = 0; j < 3; ++j) {
                        GJ[j] = G00 * J[j] + G01 * J[3 + j];
                        GJ[3 + j] = G01 * J[j] + G11 * J[3 + j];
                    }
                    scalar_t gSc[9];
                    for (int i = 0; i < 3; ++i)
                        for (int j = 0; j < 3; ++j) gSc[3 * i + j] = J[i] * GJ[j] + J[3 + i] * GJ[3 + j];
                    scalar_t gJ[6];
                    for (int i = 0; i < 2; ++i)
                        for (int j = 0; j < 3; ++j)
                            gJ[3 * i + j] = 2 * (GJ[3 * i] * s.Sc[j] + GJ[3 * i + 1] * s.Sc[3 + j] +
                                                 GJ[3 * i + 2] * s.Sc[6 + j]);
                    const scalar_t rz = s.rz, rz2 = rz * rz, rz3 = rz2 * rz;
                    const scalar_t g_tx = gJ[2] * (-cam.fx * rz2);
                    const scalar_t g_ty = gJ[5] * (-cam.fy * rz2);
                    gp[2] += gJ[0] * (-cam.fx * rz2) + gJ[2] * (2 * cam.fx * s.tx * rz3) +
                             gJ[4] * (-cam.fy * rz2) + gJ[5] * (2 * cam.fy * s.ty * rz3);
                    if (s.clamp_x) gp[2] += g_tx * s.Lx; else gp[0] += g_tx;
                    if (s.clamp_y) gp[2] += g_ty * s.Ly; else gp[1] += g_ty;
                    // dL/dS = R^T gSc R (symmetric)
                    scalar_t tmp[9];
                    for (int i = 0; i < 3; ++i)
                        for (int j = 0; j < 3; ++j)
                            tmp[3 * i + j] = gSc[3 * i] * R[j] + gSc[3 * i + 1] * R[3 + j] + gSc[3 * i + 2] * R[6 + j];
                    for (int i = 0; i < 3; ++i)
                        for (int j = 0; j < 3; ++j)
                            gS[9 * n + 3 * i + j] += R[i] * tmp[j] + R[3 + i] * tmp[3 + j] + R[6 + i] * tmp[6 + j];
                }
                for (int j = 0; j < 3; ++j)
                    gm[3 * n + j] += R[j] * gp[0] + R[3 + j] * gp[1] + R[6 + j] * gp[2];
            }
        }
    });
    return {g_means, g_covars};
}

// quats [N,4] (wxyz, any norm), scales [N,3] -> covars [N,3,3] = R S S^T R^T.
namespace {
template <typename scalar_t>
inline void quat_rot(const scalar_t* q, scalar_t* qn, scalar_t& inv_n, bool& clamped, scalar_t* R) {
    const scalar_t n2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3];
    clamped = !(n2 >= scalar_t(1e-24));
    inv_n = clamped ? scalar_t(1e12) : scalar_t(1) / std::sqrt(n2);
    for (int i = 0; i < 4; ++i) qn[i] = q[i] * inv_n;
    const scalar_t w = qn[0], x = qn[1], y = qn[2], z = qn[3];
    R[0] = 1 - 2 * (y * y + z * z); R[1] = 2 * (x * y - w * z); R[2] = 2 * (x * z + w * y);
    R[3] = 2 * (x * y + w * z); R[4] = 1 - 2 * (x * x + z * z); R[5] = 2 * (y * z - w * x);
    R[6] = 2 * (x * z - w * y); R[7] = 2 * (y * z + w * x); R[8] = 1 - 2 * (x * x + y * y);
}
}  // namespace

torch::Tensor covar_forward(torch::Tensor quats, torch::Tensor scales) {
    const int nthr = num_threads();
    const int64_t N = quats.size(0);
    auto out = torch::empty({N, 3, 3}, quats.options());
    AT_DISPATCH_FLOATING_TYPES(quats.scalar_type(), "dshgs_covar_forward", [&] {
        const scalar_t* qp = quats.data_ptr<scalar_t>();
        const scalar_t* sp = scales.data_ptr<scalar_t>();
        scalar_t* o = out.data_ptr<scalar_t>();
_Pragma("omp parallel for num_threads(nthr) schedule(static)")
        for (int64_t n = 0; n < N; ++n) {
            scalar_t qn[4], R[9], inv_n;
            bool cl;
            quat_rot(qp + 4 * n, qn, inv_n, cl, R);
            scalar_t M[9];
            for (int i = 0; i < 3; ++i)
                for (int j = 0; j < 3; ++j) M[3 * i + j] = R[3 * i + j] * sp[3 * n + j];
            for (int i = 0; i < 3; ++i)
                for (int j = 0; j < 3; ++j)
                    o[9 * n + 3 * i + j] = M[3 * i] * M[3 * j] + M[3 * i + 1] * M[3 * j + 1] + M[3 * i + 2] * M[3 * j + 2];
        }
    });
    return out;
}

std::vector<torch::Tensor> covar_backward(torch::Tensor quats, torch::Tensor scales,
                                          torch::Tensor g_covars) {
    const int nthr = num_threads();
    const int64_t N = quats.size(0);
    auto gq = torch::zeros_like(quats);
    auto gs = torch::zeros_like(scales);
    g_covars = g_covars.contiguous();
    AT_DISPATCH_FLOATING_TYPES(quats.scalar_type(), "dshgs_covar_backward", [&] {
        const scalar_t* qp = quats.data_ptr<scalar_t>();
        const scalar_t* sp = scales.data_ptr<scalar_t>();
        const scalar_t* g = g_covars.data_ptr<scalar_t>();
        scalar_t* gqp = gq.data_ptr<scalar_t>();
        scalar_t* gsp = gs.data_ptr<scalar_t>();
_Pragma("omp parallel for num_threads(nthr) schedule(static)")
        for (int64_t n = 0; n < N; ++n) {
            scalar_t qn[4], R[9], inv_n;
            bool cl;
            quat_rot(qp + 4 * n, qn, inv_n, cl, R);
            const scalar_t* s = sp + 3 * n;
            const scalar_t* Gs = g + 9 * n;
            scalar_t G[9];  // symmetric part: Sigma = M M^T, dL/dM = (G + G^T) M
            for (int i = 0; i < 3; ++i)
                for (int j = 0; j < 3; ++j) G[3 * i + j] = Gs[3 * i + j] + Gs[3 * j + i];
            scalar_t M[9], GM[9], GR[9];
            for (int i = 0; i < 3; ++i)
                for (int j = 0; j < 3; ++j) M[3 * i + j] = R[3 * i + j] * s[j];
            for (int i = 0; i < 3; ++i)
                for (int j = 0; j < 3; ++j)
                    GM[3 * i + j] = G[3 * i] * M[j] + G[3 * i + 1] * M[3 + j] + G[3 * i + 2] * M[6 + j];
            for (int j = 0; j < 3; ++j) {
                gsp[3 * n + j] = GM[j] * R[j] + GM[3 + j] * R[3 + j] + GM[6 + j] * R[6 + j];
                for (int i = 0; i < 3; ++i) GR[3 * i + j] = GM[3 * i + j] * s[j];
            }
            const scalar_t w = qn[0], x = qn[1], y = qn[2], z = qn[3];
            scalar_t gn[4];
            gn[0] = 2 * (-z * GR[1] + y * GR[2] + z * GR[3] - x * GR[5] - y * GR[6] + x * GR[7]);
            gn[1] = 2 * (y * GR[1] + z * GR[2] + y * GR[3] - 2 * x * GR[4] - w * GR[5] + z * GR[6] + w * GR[7] - 2 * x * GR[8]);
            gn[2] = 2 * (-2 * y * GR[0] + x * GR[1] + w * GR[2] + x * GR[3] + z * GR[5] - w * GR[6] + z * GR[7] - 2 * y * GR[8]);
            gn[3] = 2 * (-2 * z * GR[0] - w * GR[1] + x * GR[2] + w * GR[3] - 2 * z * GR[4] + y * GR[5] + x * GR[6] + y * GR[7]);
            if (cl) {
                for (int i = 0; i < 4; ++i) gqp[4 * n + i] = gn[i] * inv_n;
            } else {
                const scalar_t dot = qn[0] * gn[0] + qn[1] * gn[1] + qn[2] * gn[2] + qn[3] * gn[3];
                for (int i = 0; i < 4; ++i) gqp[4 * n + i] = (gn[i] - qn[i] * dot) * inv_n;
            }
        }
    });
    return {gq, gs};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
    m.def("forward", &forward, "tile-based Gaussian compositing (forward)");
    m.def("backward", &backward, "tile-based Gaussian compositing (backward)");
    m.def("project_forward", &project_forward, "EWA projection (forward)");
    m.def("project_backward", &project_backward, "EWA projection (backward)");
    m.def("covar_forward", &covar_forward, "covariance from quaternion and scale (forward)");
    m.def("covar_backward", &covar_backward, "covariance from quaternion and scale (backward)");
}
