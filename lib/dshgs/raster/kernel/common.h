// Tile constants, threads, pixel ranges and the scalar exp of the compositing loops.
// Part of cpu_kernel.cpp's one translation unit: included, in order, inside its anonymous
// namespace, after the system headers. Not a standalone header.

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
