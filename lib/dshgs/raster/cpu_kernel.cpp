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
#include <numeric>
#include <vector>

#ifdef _OPENMP
#include <omp.h>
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
        const scalar_t* d = depths + c * N;
        std::stable_sort(order.begin(), order.end(),
                         [d](int32_t i, int32_t j) { return d[i] < d[j]; });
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

template <typename scalar_t>
void forward_impl(const scalar_t* means2d, const scalar_t* conics, const scalar_t* colors,
                  const scalar_t* opacities, const int32_t* radii, const int64_t* offsets,
                  const int32_t* ids, int64_t C, int64_t N, int64_t D, int W, int H,
                  scalar_t* render, scalar_t* T_final, int32_t* last_out) {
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
                        const scalar_t alpha = std::min(scalar_t(ALPHA_MAX), op * std::exp(power));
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

template <typename scalar_t>
void backward_impl(const scalar_t* means2d, const scalar_t* conics, const scalar_t* colors,
                   const scalar_t* opacities, const int32_t* radii, const int64_t* offsets,
                   const int32_t* ids, const scalar_t* T_final, const int32_t* last_in,
                   const scalar_t* g_render, const scalar_t* g_alpha, int64_t C, int64_t N,
                   int64_t D, int W, int H, scalar_t* g_means2d, scalar_t* g_conics,
                   scalar_t* g_colors, scalar_t* g_opac) {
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
                        const scalar_t Gv = std::exp(power);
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
        forward_impl<scalar_t>(means2d.data_ptr<scalar_t>(), conics.data_ptr<scalar_t>(),
                               colors.data_ptr<scalar_t>(), opacities.data_ptr<scalar_t>(),
                               radii.data_ptr<int32_t>(), offsets.data_ptr<int64_t>(),
                               flat_ids.data_ptr<int32_t>(), C, N, D, W, H,
                               render.data_ptr<scalar_t>(), T_final.data_ptr<scalar_t>(),
                               last.data_ptr<int32_t>());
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
        backward_impl<scalar_t>(
            means2d.data_ptr<scalar_t>(), conics.data_ptr<scalar_t>(),
            colors.data_ptr<scalar_t>(), opacities.data_ptr<scalar_t>(),
            radii.data_ptr<int32_t>(), offsets.data_ptr<int64_t>(), flat_ids.data_ptr<int32_t>(),
            T_final.data_ptr<scalar_t>(), last.data_ptr<int32_t>(),
            g_render.data_ptr<scalar_t>(), g_alpha.data_ptr<scalar_t>(), C, N, D, W, H,
            gm.data_ptr<scalar_t>(), gc.data_ptr<scalar_t>(), gcol.data_ptr<scalar_t>(),
            go.data_ptr<scalar_t>());
    });
    return {gm, gc, gcol, go};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
    m.def("forward", &forward, "tile-based Gaussian compositing (forward)");
    m.def("backward", &backward, "tile-based Gaussian compositing (backward)");
}
