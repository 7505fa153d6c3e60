// The vector types and lane-wise primitives (select, exp of NV vectors, ...).
// Part of cpu_kernel.cpp's one translation unit: included, in order, inside its anonymous
// namespace, after the system headers. Not a standalone header.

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
