// Compositing forward and exact backward, scalar (float64, and float32 fallback).
// Part of cpu_kernel.cpp's one translation unit: included, in order, inside its anonymous
// namespace, after the system headers. Not a standalone header.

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
