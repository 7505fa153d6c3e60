// Compositing forward and backward, float32, SIMD over a tile's pixels.
// Part of cpu_kernel.cpp's one translation unit: included, in order, inside its anonymous
// namespace, after the system headers. Not a standalone header.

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
