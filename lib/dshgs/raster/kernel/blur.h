// Separable blur of image planes with zero padding ("same" size): the window statistics
// of the SSIM loss (train/losses.py). Part of cpu_kernel.cpp's one translation unit.
//
// Why here: PyTorch's CPU depthwise conv2d (mkldnn) spent ~20 ms of a 480x270 training
// step on the SSIM's four blurs, 70 % of the loss; these loops are a few ms. Each output
// is sum_k w[k] in[i + k - r] in increasing k, whatever the thread count, so the result
// is bit-reproducible (conv2d's order differs: agreement to float rounding).

// One pass along a row: out[x] = sum_k w[k] in[x + k - r], zero outside [0, W).
template <typename T>
void blur_row(const T* in, T* out, int W, const T* w, int K, std::vector<T>& pad) {
    const int r = K / 2;
    pad.assign(static_cast<size_t>(W + 2 * r), T(0));
    std::memcpy(pad.data() + r, in, sizeof(T) * static_cast<size_t>(W));
    const T* p = pad.data();
    for (int x = 0; x < W; ++x) out[x] = w[0] * p[x];
    for (int k = 1; k < K; ++k) {
        const T wk = w[k];
        const T* pk = p + k;
        for (int x = 0; x < W; ++x) out[x] += wk * pk[x];
    }
}

// in, out: P planes of H x W (contiguous); w: K taps (K odd). Horizontal pass into tmp,
// then vertical into out; both split over (plane, row) between the threads.
template <typename T>
void blur_planes(const T* in, T* out, T* tmp, int64_t P, int H, int W, const T* w, int K) {
    const int r = K / 2;
    const int64_t rows = P * H;
    const int64_t plane = static_cast<int64_t>(H) * W;
#pragma omp parallel num_threads(num_threads())
    {
        std::vector<T> pad;
#pragma omp for schedule(static)
        for (int64_t i = 0; i < rows; ++i) blur_row(in + i * W, tmp + i * W, W, w, K, pad);
#pragma omp for schedule(static)
        for (int64_t i = 0; i < rows; ++i) {
            const int64_t pl = i / H;
            const int y = static_cast<int>(i % H);
            const T* src = tmp + pl * plane;
            T* dst = out + i * W;
            std::fill(dst, dst + W, T(0));  // 0 + w s is w s exactly: the same sums as without it
            for (int k = std::max(0, r - y); k < std::min(K, H + r - y); ++k) {
                const T wk = w[k];
                const T* s = src + static_cast<int64_t>(y + k - r) * W;
                for (int x = 0; x < W; ++x) dst[x] += wk * s[x];
            }
        }
    }
}
