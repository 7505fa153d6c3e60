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
//
// The file also holds the projection and the covariance from quaternion and scale (both
// with hand-written backwards), which run 8 Gaussians per vector for float32. Only the
// PyTorch glue at the bottom touches torch; everything above it is plain C++.
#include <torch/extension.h>

#include <algorithm>
#include <array>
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

// An order-preserving unsigned key for a float: a < b (as floats) <=> key(a) < key(b);
// -0 and +0 share a key (they compare equal), NaN sorts last.
inline uint32_t depth_key(float d) {
    if (d != d) return 0xFFFFFFFFu;
    d += 0.0f;  // -0 -> +0
    uint32_t u;
    std::memcpy(&u, &d, 4);
    return (u & 0x80000000u) ? ~u : (u | 0x80000000u);
}

// Sorts `order` by `key`, ties in input order (so, for indices given in increasing
// order, the order std::sort gives on (depth, index) pairs): an LSD radix sort, three
// stable passes of 11 bits, all histograms counted in one read, and a digit that every
// key shares skipped (depths in a narrow range share their top bits); several times
// faster than a comparison sort at these sizes.
inline void radix_sort(std::vector<uint32_t>& key, std::vector<int32_t>& order) {
    constexpr int BITS = 11, PASSES = 3, BUCKETS = 1 << BITS;
    const size_t n = order.size();
    if (n < 2) return;
    static thread_local std::vector<uint32_t> key2;
    static thread_local std::vector<int32_t> tmp;
    if (key2.size() < n) {
        key2.resize(n);
        tmp.resize(n);
    }
    std::vector<uint32_t> count(PASSES * BUCKETS, 0);
    for (size_t i = 0; i < n; ++i) {
        const uint32_t k = key[i];
        for (int d = 0; d < PASSES; ++d) ++count[d * BUCKETS + ((k >> (d * BITS)) & (BUCKETS - 1))];
    }
    uint32_t* src_k = key.data();
    int32_t* src_o = order.data();
    uint32_t* dst_k = key2.data();
    int32_t* dst_o = tmp.data();
    for (int d = 0; d < PASSES; ++d) {
        uint32_t* c = count.data() + d * BUCKETS;
        const int shift = d * BITS;
        if (c[(src_k[0] >> shift) & (BUCKETS - 1)] == n) continue;  // one bucket: nothing moves
        uint32_t sum = 0;
        for (int b = 0; b < BUCKETS; ++b) {
            const uint32_t v = c[b];
            c[b] = sum;
            sum += v;
        }
        for (size_t i = 0; i < n; ++i) {
            const uint32_t dst = c[(src_k[i] >> shift) & (BUCKETS - 1)]++;
            dst_k[dst] = src_k[i];
            dst_o[dst] = src_o[i];
        }
        std::swap(src_k, dst_k);
        std::swap(src_o, dst_o);
    }
    if (src_o != order.data()) std::copy(src_o, src_o + n, order.data());
}

template <typename scalar_t>
void sort_by_depth(std::vector<int32_t>& order, std::vector<scalar_t>& depth) {
    if constexpr (std::is_same<scalar_t, float>::value) {
        std::vector<uint32_t> key(order.size());
        for (size_t i = 0; i < order.size(); ++i) key[i] = depth_key(depth[i]);
        radix_sort(key, order);
    } else {
        std::vector<std::pair<scalar_t, int32_t>> keyed(order.size());
        for (size_t i = 0; i < order.size(); ++i) keyed[i] = {depth[i], order[i]};
        std::sort(keyed.begin(), keyed.end());
        for (size_t i = 0; i < order.size(); ++i) order[i] = keyed[i].second;
    }
}

template <typename scalar_t>
Binning bin_gaussians(const scalar_t* means2d, const int32_t* radii, const scalar_t* depths,
                      int64_t C, int64_t N, int W, int H) {
    const int tiles_x = (W + TILE - 1) / TILE;
    const int tiles_y = (H + TILE - 1) / TILE;
    const int64_t n_tiles = static_cast<int64_t>(tiles_x) * tiles_y;
    Binning out;
    out.offsets.assign(C * n_tiles + 1, 0);
    // Tile range (x0, x1, y0, y1) of every Gaussian, found and counted in index order
    // (sequential reads); the fill reads it in depth order.
    static thread_local std::vector<std::array<int16_t, 4>> rect;  // reused: no page faults
    if (static_cast<int64_t>(rect.size()) < N) rect.resize(N);
    std::vector<int32_t> order;
    std::vector<scalar_t> depth;
    order.reserve(N);
    depth.reserve(N);
    std::vector<int64_t> pos(n_tiles);
    for (int64_t c = 0; c < C; ++c) {
        order.clear();
        depth.clear();
        int64_t* cnt = out.offsets.data() + 1 + c * n_tiles;  // counts, then ends
        for (int64_t g = 0; g < N; ++g) {
            const int64_t k = c * N + g;
            if (!(radii[2 * k] > 0 && radii[2 * k + 1] > 0)) continue;
            int x0, x1, y0, y1;
            pixel_range(means2d[2 * k], radii[2 * k], W, x0, x1);
            pixel_range(means2d[2 * k + 1], radii[2 * k + 1], H, y0, y1);
            if (x0 > x1 || y0 > y1) continue;
            x0 /= TILE; x1 /= TILE; y0 /= TILE; y1 /= TILE;
            rect[g] = {int16_t(x0), int16_t(x1), int16_t(y0), int16_t(y1)};
            const int w = x1 - x0, h = y1 - y0;
            if (w <= 1 && h <= 1) {  // up to 2 x 2 tiles (most): branch-free
                const int t = y0 * tiles_x + x0, dy = h * tiles_x;
                cnt[t] += 1;
                cnt[t + w] += w;
                cnt[t + dy] += h;
                cnt[t + dy + w] += w & h;
            } else {
                for (int ty = y0; ty <= y1; ++ty)
                    for (int tx = x0; tx <= x1; ++tx) cnt[ty * tiles_x + tx] += 1;
            }
            order.push_back(static_cast<int32_t>(g));
            depth.push_back(depths[k]);
        }
        // Depth-sort once per camera; binning in that order leaves every tile list sorted.
        sort_by_depth(order, depth);
        for (int64_t t = 0; t < n_tiles; ++t) {
            pos[t] = cnt[t - 1];  // this tile's start: the previous tile's end
            cnt[t] += cnt[t - 1];
        }
        const int64_t spare = cnt[n_tiles - 1];  // a write-off slot past the camera's end
        out.ids.resize(spare + 1);
        int32_t* ids = out.ids.data();
        int64_t* p = pos.data();
        for (int32_t g : order) {
            const std::array<int16_t, 4> r = rect[g];
            const int w = r[1] - r[0], h = r[3] - r[2];
            if (w <= 1 && h <= 1) {  // branch-free, as in the count
                const int t = r[2] * tiles_x + r[0], dy = h * tiles_x;
                ids[p[t]++] = g;
                ids[w ? p[t + w] : spare] = g;
                p[t + w] += w;
                ids[h ? p[t + dy] : spare] = g;
                p[t + dy] += h;
                ids[(w & h) ? p[t + dy + w] : spare] = g;
                p[t + dy + w] += w & h;
            } else {
                for (int ty = r[2]; ty <= r[3]; ++ty)
                    for (int tx = r[0]; tx <= r[1]; ++tx) ids[p[ty * tiles_x + tx]++] = g;
            }
        }
        out.ids.pop_back();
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
// The loops are bound by the latency of each vector's dependency chain (exp, then the
// compositing), not by arithmetic: vectors are therefore evaluated in groups whose
// statements are interleaved (vexp_n), after a cheap first pass that drops the vectors
// of the box where no lane can pass.
// Written with GCC/Clang vector extensions, so it compiles to AVX2 under
// -march=native and to narrower units elsewhere.
// ---------------------------------------------------------------------------------
typedef float v8f __attribute__((vector_size(32)));
typedef int32_t v8i __attribute__((vector_size(32)));
constexpr int LANES = 8;
constexpr int VPR = TILE / LANES;            // vectors per tile row
constexpr int TILE_VEC = TILE_PIX / LANES;   // vectors per tile
// Vectors evaluated together in the compositing loops (see vexp_n), measured best on
// Zen 1 / AVX2: the forward groups up to 4 (a shorter group takes a shorter variant), the
// backward 4 or 2 (padded with a scratch vector whose lanes are all off).
#ifndef FWD_GROUP
#define FWD_GROUP 4
#endif
#ifndef BWD_GROUP
#define BWD_GROUP 4
#endif
#ifndef PREFETCH
#define PREFETCH 4  // list entries ahead
#endif

inline v8f splat(float a) { return v8f{} + a; }
inline v8i splati(int32_t a) { return v8i{} + a; }
// Lane-wise m ? a : b. Every mask here is a comparison result (all bits set or clear),
// so a blend on the sign bit suffices; the generic `m ? a : b` tests m != 0 and costs
// extra instructions.
#ifdef __AVX__
inline v8f select(v8i m, v8f a, v8f b) {
    return reinterpret_cast<v8f>(_mm256_blendv_ps(reinterpret_cast<__m256>(b),
                                                  reinterpret_cast<__m256>(a),
                                                  reinterpret_cast<__m256>(m)));
}
inline v8i select(v8i m, v8i a, v8i b) {
    return reinterpret_cast<v8i>(select(m, reinterpret_cast<v8f>(a), reinterpret_cast<v8f>(b)));
}
#else
inline v8f select(v8i m, v8f a, v8f b) { return m ? a : b; }
inline v8i select(v8i m, v8i a, v8i b) { return m ? a : b; }
#endif
// Lane-wise m ? a : 0.
inline v8f keep(v8i m, v8f a) { return reinterpret_cast<v8f>(m & reinterpret_cast<v8i>(a)); }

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

// exp of NV vectors, lane-wise: the scalar fast_exp's range reduction (round-to-nearest
// by the 1.5 * 2^23 trick) and polynomial, the polynomial evaluated in Estrin's form
// (shorter dependency chains than Horner's, same accuracy: relative error below 1e-7 on
// [-16, 0]). Each step is written for all NV vectors at once, so that their independent
// chains are interleaved in program order: out-of-order execution cannot look far enough
// ahead to overlap them otherwise, and the compositing loops are bound by this latency.
// Inputs are clamped to [-16, 0] first: every lane below -5.55 (alpha < 1/255 for any
// opacity <= 1) is masked off by the callers, and the clamp keeps those lanes from
// producing denormals, which cost ~100 cycles each on some CPUs.
template <int NV>
inline void vexp_n(v8f* x) {
    v8f n[NV], r[NV], p[NV];
#pragma GCC unroll 8
    for (int s = 0; s < NV; ++s) {
        x[s] = select(x[s] < -16.0f, splat(-16.0f), x[s]);
        x[s] = select(x[s] > 0.0f, splat(0.0f), x[s]);
    }
#pragma GCC unroll 8
    for (int s = 0; s < NV; ++s) n[s] = (x[s] * 1.44269504088896341f + 12582912.0f) - 12582912.0f;
#pragma GCC unroll 8
    for (int s = 0; s < NV; ++s) r[s] = x[s] - n[s] * 0.693359375f;
#pragma GCC unroll 8
    for (int s = 0; s < NV; ++s) r[s] = r[s] - n[s] * -2.12194440e-4f;
#pragma GCC unroll 8
    for (int s = 0; s < NV; ++s) {
        const v8f r2 = r[s] * r[s];
        const v8f e54 = r[s] * 1.9875691500E-4f + 1.3981999507E-3f;
        const v8f e32 = r[s] * 8.3334519073E-3f + 4.1665795894E-2f;
        const v8f e10 = r[s] * 1.6666665459E-1f + 5.0000001201E-1f;
        p[s] = (e54 * r2 + e32) * r2 + e10;
        p[s] = p[s] * r2 + r[s] + 1.0f;
    }
#pragma GCC unroll 8
    for (int s = 0; s < NV; ++s)
        x[s] = reinterpret_cast<v8f>(reinterpret_cast<v8i>(p[s]) +
                                     (__builtin_convertvector(n[s], v8i) << 23));
}

// Calls f(std::integral_constant<int, n>()) for a run-time n in 1..MAXN.
template <int MAXN, typename F>
inline void dispatch_group(int n, F&& f) {
    if constexpr (MAXN >= 1) {
        if (n == MAXN) return f(std::integral_constant<int, MAXN>());
        dispatch_group<MAXN - 1>(n, f);
    }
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
        v8f T[TILE_VEC], acc[D][TILE_VEC], pw[TILE_VEC];  // pw: each vector's power
        v8i last[TILE_VEC], done[TILE_VEC], okv[TILE_VEC];  // okv: the cheap tests' lanes
#pragma omp for schedule(dynamic, 1)
        for (int64_t t = 0; t < total; ++t) {
            const int64_t c = t / n_tiles;
            const TileGeom tg(static_cast<int>(t % n_tiles), tiles_x, W, H);
            // Lanes outside the image start "done", so that a vector is skipped as soon as
            // its pixels inside the image are done, and the tile stops when all are.
            uint32_t vec_done = 0;  // bit q: every lane of vector q is done
            for (int q = 0; q < TILE_VEC; ++q) {
                T[q] = splat(1.0f);
                for (int ch = 0; ch < D; ++ch) acc[ch][q] = splat(0.0f);
                last[q] = splati(0);
                const int y = tg.Y0 + q / VPR;
                done[q] = (tg.xi[q % VPR] >= tg.X1) | splati(y >= tg.Y1 ? -1 : 0);
                if (lane_bits(done[q]) == 0xFF) vec_done |= 1u << q;
            }
            const int64_t start = offsets[t], end = offsets[t + 1];
            for (int64_t i = start; i < end && vec_done != 0xFFFFFFFFu; ++i) {
                // The lists are in depth order, so records are read at random: with many
                // Gaussians they are out of cache, and fetching ahead hides the misses.
                if (i + PREFETCH < end) {
                    const int64_t kp = c * N + ids[i + PREFETCH];
                    __builtin_prefetch(&rec[kp]);
                    __builtin_prefetch(colors + kp * D);
                }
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
                // Two passes over the vectors of the box. The first evaluates the cheap
                // tests (inside the box, not done, power in [power_lo, 0]) for every vector
                // and keeps those where a lane passes; the second evaluates exp and the
                // compositing for those, NV at a time and each statement over all NV: a
                // vector is a long chain of dependent operations (exp alone is ~10 deep),
                // and interleaving independent chains in program order hides their latency,
                // which otherwise bounds this loop (out-of-order execution cannot look far
                // enough ahead to overlap them).
                uint32_t pass = 0;
                for (uint32_t live = box_vectors(y0 - tg.Y0, y1 - tg.Y0, h0, h1) & ~vec_done;
                     live; live &= live - 1) {
                    const int q = __builtin_ctz(live), h = q % VPR;
                    const float dy = g.v - (float(tg.Y0 + q / VPR) + 0.5f);
                    const float rb = g.B * dy, rc = g.Cq * dy * dy;
                    const v8f dx = g.u - tg.px[h];
                    const v8f power = (g.A * dx + rb) * dx + rc;
                    const v8i ok = ~done[q] & inbox[h] & (power <= 0.0f) & (power >= g.power_lo);
                    pw[q] = power;
                    okv[q] = ok;
                    pass |= uint32_t(any(ok)) << q;
                }
                auto eval = [&](const int* qs, auto nv) {
                    constexpr int NV = decltype(nv)::value;
                    v8f alpha[NV], Tq[NV], test_T[NV];
                    v8i ok[NV], stop[NV], add[NV];
#pragma GCC unroll 8
                    for (int s = 0; s < NV; ++s) alpha[s] = pw[qs[s]];
                    vexp_n<NV>(alpha);
#pragma GCC unroll 8
                    for (int s = 0; s < NV; ++s) {
                        alpha[s] = g.op * alpha[s];
                        alpha[s] = select(alpha[s] > float(ALPHA_MAX), splat(float(ALPHA_MAX)), alpha[s]);
                        ok[s] = okv[qs[s]] & (alpha[s] >= float(ALPHA_MIN));
                        Tq[s] = T[qs[s]];
                        test_T[s] = Tq[s] * (1.0f - alpha[s]);
                        stop[s] = ok[s] & (test_T[s] < float(T_MIN));
                        add[s] = ok[s] & ~stop[s];
                    }
#pragma GCC unroll 8
                    for (int s = 0; s < NV; ++s) {
                        const int q = qs[s];
                        // branch-free: a stop is rare and unpredictable
                        done[q] |= stop[s];
                        vec_done |= uint32_t(lane_bits(done[q]) == 0xFF) << q;
                        const v8f w = keep(add[s], alpha[s] * Tq[s]);
                        for (int ch = 0; ch < D; ++ch) acc[ch][q] += w * col[ch];
                        T[q] = select(add[s], test_T[s], Tq[s]);
                        last[q] = select(add[s], j1, last[q]);
                    }
                };
                int qs[FWD_GROUP];
                while (pass) {
                    int n = 0;
                    for (; n < FWD_GROUP && pass; ++n, pass &= pass - 1) qs[n] = __builtin_ctz(pass);
                    dispatch_group<FWD_GROUP>(n, [&](auto nv) { eval(qs, nv); });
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
        // index TILE_VEC is a scratch vector with every lane off (pads a group of NV)
        v8f T[TILE_VEC + 1], Tf[TILE_VEC + 1], ga[TILE_VEC + 1], la[TILE_VEC + 1];
        v8f acc[D][TILE_VEC + 1], lc[D][TILE_VEC + 1], gp[D][TILE_VEC + 1];
        v8f pw[TILE_VEC + 1];
        v8i last[TILE_VEC + 1], okv[TILE_VEC + 1];
        T[TILE_VEC] = Tf[TILE_VEC] = ga[TILE_VEC] = la[TILE_VEC] = pw[TILE_VEC] = splat(0.0f);
        for (int ch = 0; ch < D; ++ch) acc[ch][TILE_VEC] = lc[ch][TILE_VEC] = gp[ch][TILE_VEC] = splat(0.0f);
        last[TILE_VEC] = okv[TILE_VEC] = splati(0);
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
                if (j >= PREFETCH) {  // as in the forward, and the gradient row too
                    const int64_t kp = c * N + ids[start + j - PREFETCH];
                    __builtin_prefetch(&rec[kp]);
                    __builtin_prefetch(colors + kp * D);
                    __builtin_prefetch(mybuf + kp * G, 1);
                }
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
                v8f m_x{}, m_y{}, m_xx{}, m_xy{}, m_yy{}, s_o{}, s_col[D];
                for (int ch = 0; ch < D; ++ch) s_col[ch] = splat(0.0f);
                bool touched = false;
                // Two passes, as in forward_simd: the cheap tests for every vector of the
                // box first, then exp and the gradients for those where a lane passes, NV
                // at a time. The accumulators s_* take the vectors in increasing q.
                uint32_t pass = 0;
                for (uint32_t live = box_vectors(y0 - tg.Y0, y1 - tg.Y0, h0, h1) & joined; live;
                     live &= live - 1) {
                    const int q = __builtin_ctz(live), h = q % VPR;
                    const float dy = g.v - (float(tg.Y0 + q / VPR) + 0.5f);
                    const float rb = g.B * dy, rc = g.Cq * dy * dy;
                    const v8f dx = g.u - tg.px[h];
                    const v8f power = (g.A * dx + rb) * dx + rc;
                    const v8i ok = (vj < last[q]) & inbox[h] & (power <= 0.0f) & (power >= g.power_lo);
                    pw[q] = power;
                    okv[q] = ok;
                    pass |= uint32_t(any(ok)) << q;
                }
                // Per vector the row offset dy is one number, so the sums over lanes that
                // the gradients of the mean and the conic need are kept as five moments of
                // dpow = dL/dpower: sum dpow dx, dpow dy, dpow dx^2, dpow dx dy, dpow dy^2
                // (m_x, m_y, m_xx, m_xy, m_yy), combined with the conic after the sum.
                auto eval = [&](const int* qs, auto nv) {
                    constexpr int NV = decltype(nv)::value;
                    v8f Gv[NV], raw[NV], alpha[NV];
                    v8i ok[NV];
#pragma GCC unroll 8
                    for (int s = 0; s < NV; ++s) Gv[s] = pw[qs[s]];
                    vexp_n<NV>(Gv);
                    int any_ok = 0;
#pragma GCC unroll 8
                    for (int s = 0; s < NV; ++s) {
                        raw[s] = g.op * Gv[s];
                        alpha[s] = select(raw[s] > float(ALPHA_MAX), splat(float(ALPHA_MAX)), raw[s]);
                        ok[s] = okv[qs[s]] & (alpha[s] >= float(ALPHA_MIN));
                        any_ok |= lane_bits(ok[s]);
                    }
                    if (!any_ok) return;
                    touched = true;
                    v8f inv_one_m[NV], Tn[NV], w[NV], dL[NV];
#pragma GCC unroll 8
                    for (int s = 0; s < NV; ++s) {
                        const int q = qs[s];
                        inv_one_m[s] = 1.0f / (1.0f - alpha[s]);  // one division, used twice
                        Tn[s] = select(ok[s], T[q] * inv_one_m[s], T[q]);
                        T[q] = Tn[s];
                        w[s] = keep(ok[s], alpha[s] * Tn[s]);
                    }
#pragma GCC unroll 8
                    for (int s = 0; s < NV; ++s) {
                        const int q = qs[s];
                        const v8f lq = la[q];
                        dL[s] = splat(0.0f);
                        for (int ch = 0; ch < D; ++ch) {
                            // colour behind this Gaussian: lq lc + (1 - lq) acc
                            const v8f an = acc[ch][q] + lq * (lc[ch][q] - acc[ch][q]);
                            acc[ch][q] = select(ok[s], an, acc[ch][q]);
                            lc[ch][q] = select(ok[s], splat(col[ch]), lc[ch][q]);
                            dL[s] += (col[ch] - an) * gp[ch][q];
                            s_col[ch] += w[s] * gp[ch][q];
                        }
                        dL[s] = dL[s] * Tn[s] + Tf[q] * inv_one_m[s] * ga[q];
                        la[q] = select(ok[s], alpha[s], lq);
                    }
#pragma GCC unroll 8
                    for (int s = 0; s < NV; ++s) {
                        const int q = qs[s], h = q % VPR;
                        const float dy = g.v - (float(tg.Y0 + q / VPR) + 0.5f);
                        const v8f dx = g.u - tg.px[h];
                        // the 0.99 clamp passes no gradient
                        const v8f dLm = keep(ok[s] & (raw[s] <= float(ALPHA_MAX)), dL[s]);
                        const v8f dpow = raw[s] * dLm;
                        const v8f t = dpow * dx;
                        m_x += t;
                        m_xx += t * dx;
                        m_xy += t * dy;
                        m_y += dpow * dy;
                        m_yy += dpow * (dy * dy);
                        s_o += Gv[s] * dLm;
                    }
                };
                int qs[BWD_GROUP];
                while (pass) {
                    int n = 0;
                    for (; n < BWD_GROUP && pass; ++n, pass &= pass - 1) qs[n] = __builtin_ctz(pass);
                    // a half group when few vectors are left (small Gaussians)
                    const bool half = n <= BWD_GROUP / 2;
                    for (; n < BWD_GROUP; ++n) qs[n] = TILE_VEC;  // pad with the scratch vector
                    if (half) eval(qs, std::integral_constant<int, BWD_GROUP / 2>());
                    else eval(qs, std::integral_constant<int, BWD_GROUP>());
                }
                if (touched) {
                    // power = -0.5 (a dx^2 + cc dy^2) - b dx dy, dx = u - px, dy = v - py
                    const float mx = hsum(m_x), my = hsum(m_y);
                    float* dst = mybuf + k * G;
                    dst[0] -= a * mx + b * my;
                    dst[1] -= b * mx + cc * my;
                    dst[2] -= 0.5f * hsum(m_xx);
                    dst[3] -= hsum(m_xy);
                    dst[4] -= 0.5f * hsum(m_yy);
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

// A tensor that takes over a vector's storage (no copy).
template <typename T>
torch::Tensor adopt(std::vector<T>&& v, torch::ScalarType type) {
    auto* owner = new std::vector<T>(std::move(v));
    return torch::from_blob(owner->data(), {static_cast<int64_t>(owner->size())},
                            [owner](void*) { delete owner; }, torch::TensorOptions().dtype(type));
}

// Returns render [C,H,W,D], T_final [C,H,W], last [C,H,W] int32 (1 + index in the tile
// list of the last Gaussian that contributed), tile_offsets [C*n_tiles+1] int64,
// flat_ids [M] int32, alpha [C,H,W,1] = 1 - T_final.
std::vector<torch::Tensor> forward(torch::Tensor means2d, torch::Tensor conics,
                                   torch::Tensor colors, torch::Tensor opacities,
                                   torch::Tensor radii, torch::Tensor depths, int64_t width,
                                   int64_t height) {
    check_inputs(means2d, conics, colors, opacities, radii);
    TORCH_CHECK(depths.is_contiguous() && depths.dim() == 2, "depths must be contiguous [C,N]");
    const int64_t C = means2d.size(0), N = means2d.size(1), D = colors.size(2);
    const int W = static_cast<int>(width), H = static_cast<int>(height);
    TORCH_CHECK(width > 0 && height > 0 && width / TILE < 32768 && height / TILE < 32768,
                "image size must be positive and below 524288 pixels a side");
    auto opts = means2d.options();
    // every pixel is written by the kernels
    auto render = torch::empty({C, H, W, D}, opts);
    auto T_final = torch::empty({C, H, W}, opts);
    auto last = torch::empty({C, H, W}, opts.dtype(torch::kInt32));
    auto alpha = torch::empty({C, H, W, 1}, opts);
    torch::Tensor offsets, flat_ids;
    AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "dshgs_raster_forward", [&] {
        Binning bins = bin_gaussians<scalar_t>(means2d.data_ptr<scalar_t>(),
                                               radii.data_ptr<int32_t>(),
                                               depths.data_ptr<scalar_t>(), C, N, W, H);
        offsets = adopt(std::move(bins.offsets), torch::kInt64);
        flat_ids = adopt(std::move(bins.ids), torch::kInt32);
        const int64_t n_pix = C * H * static_cast<int64_t>(W);
        auto finish = [&] {
            const scalar_t* T = T_final.data_ptr<scalar_t>();
            scalar_t* a = alpha.data_ptr<scalar_t>();
            for (int64_t i = 0; i < n_pix; ++i) a[i] = scalar_t(1) - T[i];
        };
        if constexpr (std::is_same<scalar_t, float>::value) {
            auto simd = [&](auto dc) {
                forward_simd<decltype(dc)::value>(
                    means2d.data_ptr<float>(), conics.data_ptr<float>(), colors.data_ptr<float>(),
                    opacities.data_ptr<float>(), radii.data_ptr<int32_t>(),
                    offsets.data_ptr<int64_t>(), flat_ids.data_ptr<int32_t>(), C, N, W, H,
                    render.data_ptr<float>(), T_final.data_ptr<float>(), last.data_ptr<int32_t>());
                finish();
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
        finish();
    });
    return {render, T_final, last, offsets, flat_ids, alpha};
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
    // written in full, except the scalar code's colour gradients, which it adds to
    auto gm = torch::empty_like(means2d);
    auto gc = torch::empty_like(conics);
    const bool simd = means2d.scalar_type() == torch::kFloat && D >= 1 && D <= 5;
    auto gcol = simd ? torch::empty_like(colors) : torch::zeros_like(colors);
    auto go = torch::empty_like(opacities);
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

// means [N,3], covars [N,3,3], opacities [C,N], viewmats [C,4,4], Ks [C,3,3] ->
// means2d [C,N,2], conics [C,N,3], depths [C,N], radii [C,N,2] int32, visible [C,N] bool
// (radii > 0).
std::vector<torch::Tensor> project_forward(torch::Tensor means, torch::Tensor covars,
                                           torch::Tensor opacities, torch::Tensor viewmats,
                                           torch::Tensor Ks, int64_t width, int64_t height,
                                           double near, double far, double eps2d) {
    const int64_t N = means.size(0), C = viewmats.size(0);
    auto opts = means.options();
    auto means2d = torch::empty({C, N, 2}, opts);
    auto conics = torch::empty({C, N, 3}, opts);
    auto depths = torch::empty({C, N}, opts);
    auto radii = torch::zeros({C, N, 2}, opts.dtype(torch::kInt32));
    AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "dshgs_project_forward", [&] {
        project_forward_cpu<scalar_t>(
            means.data_ptr<scalar_t>(), covars.data_ptr<scalar_t>(), opacities.data_ptr<scalar_t>(),
            viewmats.data_ptr<scalar_t>(), Ks.data_ptr<scalar_t>(), C, N, static_cast<int>(width),
            static_cast<int>(height), static_cast<scalar_t>(near), static_cast<scalar_t>(far),
            static_cast<scalar_t>(eps2d), means2d.data_ptr<scalar_t>(), conics.data_ptr<scalar_t>(),
            depths.data_ptr<scalar_t>(), radii.data_ptr<int32_t>(), num_threads());
    });
    auto visible = torch::empty({C, N}, opts.dtype(torch::kBool));
    const int32_t* rp = radii.data_ptr<int32_t>();
    bool* vis = visible.data_ptr<bool>();
    for (int64_t k = 0; k < C * N; ++k) vis[k] = rp[2 * k] > 0 && rp[2 * k + 1] > 0;
    return {means2d, conics, depths, radii, visible};
}

// Gradients of means [N,3] and covars [N,3,3] given those of means2d, conics, depths.
std::vector<torch::Tensor> project_backward(torch::Tensor means, torch::Tensor covars,
                                            torch::Tensor viewmats, torch::Tensor Ks,
                                            int64_t width, int64_t height, double near,
                                            double far, double eps2d, torch::Tensor g_means2d,
                                            torch::Tensor g_conics, torch::Tensor g_depths) {
    const int64_t N = means.size(0), C = viewmats.size(0);
    auto g_means = torch::empty_like(means);
    auto g_covars = torch::empty_like(covars);
    g_means2d = g_means2d.contiguous();
    g_conics = g_conics.contiguous();
    g_depths = g_depths.contiguous();
    AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "dshgs_project_backward", [&] {
        project_backward_cpu<scalar_t>(
            means.data_ptr<scalar_t>(), covars.data_ptr<scalar_t>(), viewmats.data_ptr<scalar_t>(),
            Ks.data_ptr<scalar_t>(), C, N, static_cast<int>(width), static_cast<int>(height),
            static_cast<scalar_t>(near), static_cast<scalar_t>(far), static_cast<scalar_t>(eps2d),
            g_means2d.data_ptr<scalar_t>(), g_conics.data_ptr<scalar_t>(),
            g_depths.data_ptr<scalar_t>(), g_means.data_ptr<scalar_t>(),
            g_covars.data_ptr<scalar_t>(), num_threads());
    });
    return {g_means, g_covars};
}

// quats [N,4] (wxyz, any norm), scales [N,3] -> covars [N,3,3] = R S S^T R^T.
torch::Tensor covar_forward(torch::Tensor quats, torch::Tensor scales) {
    const int64_t N = quats.size(0);
    auto out = torch::empty({N, 3, 3}, quats.options());
    AT_DISPATCH_FLOATING_TYPES(quats.scalar_type(), "dshgs_covar_forward", [&] {
        covar_forward_cpu<scalar_t>(quats.data_ptr<scalar_t>(), scales.data_ptr<scalar_t>(), N,
                                    out.data_ptr<scalar_t>(), num_threads());
    });
    return out;
}

std::vector<torch::Tensor> covar_backward(torch::Tensor quats, torch::Tensor scales,
                                          torch::Tensor g_covars) {
    const int64_t N = quats.size(0);
    auto gq = torch::empty_like(quats);
    auto gs = torch::empty_like(scales);
    g_covars = g_covars.contiguous();
    AT_DISPATCH_FLOATING_TYPES(quats.scalar_type(), "dshgs_covar_backward", [&] {
        covar_backward_cpu<scalar_t>(quats.data_ptr<scalar_t>(), scales.data_ptr<scalar_t>(),
                                     g_covars.data_ptr<scalar_t>(), N, gq.data_ptr<scalar_t>(),
                                     gs.data_ptr<scalar_t>(), num_threads());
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
