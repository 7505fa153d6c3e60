// Tile binning: which Gaussians touch which tile, depth-sorted (radix sort).
// Part of cpu_kernel.cpp's one translation unit: included, in order, inside its anonymous
// namespace, after the system headers. Not a standalone header.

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
