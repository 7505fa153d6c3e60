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
// Gradients are accumulated per thread and reduced in thread order. Tiles go to threads
// dynamically, so with several threads the float32 sums run in a timing-dependent order
// (agreement to ~1e-6 relative, tests/test_raster_reference.py); on one thread every
// result is bit-reproducible.
//
// The projection and the covariance from quaternion and scale (both with hand-written
// backwards) run 8 Gaussians per vector for float32. Only this file's PyTorch glue
// touches torch; the parts in kernel/ are plain C++.
//
// Layout, by job (kernel/*.h are parts of this one translation unit):
//   kernel/common.h            constants, threads, pixel ranges, scalar exp
//   kernel/binning.h           tile binning and the depth sort
//   kernel/composite_scalar.h  compositing, scalar (float64)
//   kernel/simd.h              vector types and lane-wise primitives
//   kernel/composite_simd.h    compositing, float32 SIMD over pixels
//   kernel/projection.h        projection and covariance, forward and backward
//   kernel/blur.h              separable zero-padded blur (the SSIM loss's window sums)
//   kernel/slice4d.h           4D Gaussians sliced at time t (stage 06), fwd, bwd, cull
//   this file                  the PyTorch glue and the bindings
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

#include "kernel/common.h"
#include "kernel/binning.h"
#include "kernel/composite_scalar.h"
#include "kernel/simd.h"
#include "kernel/composite_simd.h"
#include "kernel/projection.h"
#include "kernel/blur.h"
#include "kernel/slice4d.h"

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

// x [..., H, W] contiguous, taps [K] (K odd, same dtype): the separable blur of every
// [H, W] plane by taps along W then along H, zero padding, same size.
torch::Tensor blur_separable(torch::Tensor x, torch::Tensor taps) {
    TORCH_CHECK(x.device().is_cpu() && x.is_contiguous() && x.dim() >= 2, "x must be contiguous CPU [..., H, W]");
    TORCH_CHECK(taps.dim() == 1 && taps.size(0) % 2 == 1 && taps.is_contiguous() &&
                    taps.scalar_type() == x.scalar_type(), "taps must be [K], K odd, x's dtype");
    const int H = static_cast<int>(x.size(-2)), W = static_cast<int>(x.size(-1));
    const int64_t P = H > 0 && W > 0 ? x.numel() / (static_cast<int64_t>(H) * W) : 0;
    auto out = torch::empty_like(x);
    if (P == 0) return out;
    auto tmp = torch::empty_like(x);
    AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "dshgs_blur_separable", [&] {
        blur_planes<scalar_t>(x.data_ptr<scalar_t>(), out.data_ptr<scalar_t>(), tmp.data_ptr<scalar_t>(),
                              P, H, W, taps.data_ptr<scalar_t>(), static_cast<int>(taps.size(0)));
    });
    return out;
}

// ---------------------------------------------------------------------------------
// 4D Gaussians sliced at time t (gaussians4d/slicing.py's slice_at), kernel/slice4d.h.
// xyz [N,3] (rows may be strided, e.g. means4d[:, :3]), times [N] (any stride),
// log_scales, q_left, q_right contiguous [N,4], one dtype; index int64 [M] of distinct
// rows, or None for all N.
// ---------------------------------------------------------------------------------

namespace {
void check_slice_inputs(const torch::Tensor& xyz, const torch::Tensor& times,
                        const torch::Tensor& ls, const torch::Tensor& ql, const torch::Tensor& qr,
                        const c10::optional<torch::Tensor>& index) {
    TORCH_CHECK(xyz.device().is_cpu(), "slice4d needs CPU tensors");
    const int64_t N = xyz.size(0);
    TORCH_CHECK(xyz.dim() == 2 && xyz.size(1) == 3 && xyz.stride(1) == 1, "xyz must be [N,3] with unit column stride");
    TORCH_CHECK(times.dim() == 1 && times.size(0) == N, "times must be [N]");
    for (const auto* q : {&ls, &ql, &qr})
        TORCH_CHECK(q->dim() == 2 && q->size(0) == N && q->size(1) == 4 && q->is_contiguous() &&
                        q->scalar_type() == xyz.scalar_type(),
                    "log_scales, q_left, q_right must be contiguous [N,4] of xyz's dtype");
    TORCH_CHECK(times.scalar_type() == xyz.scalar_type(), "times must have xyz's dtype");
    if (index.has_value()) {
        TORCH_CHECK(index->dim() == 1 && index->scalar_type() == torch::kInt64 && index->is_contiguous(),
                    "index must be contiguous int64 [M]");
        const int64_t* idx = index->data_ptr<int64_t>();
        for (int64_t m = 0; m < index->size(0); ++m)
            TORCH_CHECK(idx[m] >= 0 && idx[m] < N, "index out of range [0, N)");
    }
}
}  // namespace

// -> mean [M,3], cov [M,3,3], p [M]
std::vector<torch::Tensor> slice4d_forward(torch::Tensor xyz, torch::Tensor times,
                                           torch::Tensor log_scales, torch::Tensor q_left,
                                           torch::Tensor q_right, c10::optional<torch::Tensor> index,
                                           double t, double min_std) {
    check_slice_inputs(xyz, times, log_scales, q_left, q_right, index);
    const int64_t M = index.has_value() ? index->size(0) : xyz.size(0);
    const int64_t* idx = index.has_value() ? index->data_ptr<int64_t>() : nullptr;
    auto opts = xyz.options();
    auto mean = torch::empty({M, 3}, opts), cov = torch::empty({M, 3, 3}, opts), p = torch::empty({M}, opts);
    AT_DISPATCH_FLOATING_TYPES(xyz.scalar_type(), "dshgs_slice4d_forward", [&] {
        slice4d_forward_cpu<scalar_t>(
            xyz.data_ptr<scalar_t>(), xyz.stride(0), times.data_ptr<scalar_t>(), times.stride(0),
            log_scales.data_ptr<scalar_t>(), q_left.data_ptr<scalar_t>(), q_right.data_ptr<scalar_t>(),
            idx, M, t, min_std * min_std, mean.data_ptr<scalar_t>(), cov.data_ptr<scalar_t>(),
            p.data_ptr<scalar_t>(), num_threads());
    });
    return {mean, cov, p};
}

// -> gradients of xyz [N,3], times [N], log_scales, q_left, q_right [N,4] (contiguous;
// zero outside index's rows) from those of mean [M,3], cov [M,3,3], p [M].
std::vector<torch::Tensor> slice4d_backward(torch::Tensor xyz, torch::Tensor times,
                                            torch::Tensor log_scales, torch::Tensor q_left,
                                            torch::Tensor q_right, c10::optional<torch::Tensor> index,
                                            double t, double min_std, torch::Tensor g_mean,
                                            torch::Tensor g_cov, torch::Tensor g_p) {
    check_slice_inputs(xyz, times, log_scales, q_left, q_right, index);
    const int64_t N = xyz.size(0);
    const int64_t M = index.has_value() ? index->size(0) : N;
    const int64_t* idx = index.has_value() ? index->data_ptr<int64_t>() : nullptr;
    g_mean = g_mean.to(xyz.scalar_type()).contiguous();
    g_cov = g_cov.to(xyz.scalar_type()).contiguous();
    g_p = g_p.to(xyz.scalar_type()).contiguous();
    TORCH_CHECK(g_mean.numel() == 3 * M && g_cov.numel() == 9 * M && g_p.numel() == M,
                "gradients must be [M,3], [M,3,3], [M]");
    auto opts = xyz.options();
    // every row is written when there is no index; otherwise only the indexed ones
    auto make = [&](std::initializer_list<int64_t> shape) {
        return idx ? torch::zeros(shape, opts) : torch::empty(shape, opts);
    };
    auto gx = make({N, 3}), gt = make({N}), gl = make({N, 4}), ga = make({N, 4}), gb = make({N, 4});
    AT_DISPATCH_FLOATING_TYPES(xyz.scalar_type(), "dshgs_slice4d_backward", [&] {
        slice4d_backward_cpu<scalar_t>(
            xyz.data_ptr<scalar_t>(), xyz.stride(0), times.data_ptr<scalar_t>(), times.stride(0),
            log_scales.data_ptr<scalar_t>(), q_left.data_ptr<scalar_t>(), q_right.data_ptr<scalar_t>(),
            idx, M, t, min_std * min_std, g_mean.data_ptr<scalar_t>(), g_cov.data_ptr<scalar_t>(),
            g_p.data_ptr<scalar_t>(), gx.data_ptr<scalar_t>(), gt.data_ptr<scalar_t>(),
            gl.data_ptr<scalar_t>(), ga.data_ptr<scalar_t>(), gb.data_ptr<scalar_t>(), num_threads());
    });
    return {gx, gt, gl, ga, gb};
}

// -> int64 [K], ascending: the Gaussians with p(t) >= cull (Gaussians4D.at_time's cull).
torch::Tensor slice4d_cull(torch::Tensor times, torch::Tensor log_scales, torch::Tensor q_left,
                           torch::Tensor q_right, double t, double min_std, double cull) {
    const int64_t N = times.size(0);
    TORCH_CHECK(times.device().is_cpu() && times.dim() == 1, "times must be CPU [N]");
    for (const auto* q : {&log_scales, &q_left, &q_right})
        TORCH_CHECK(q->dim() == 2 && q->size(0) == N && q->size(1) == 4 && q->is_contiguous() &&
                        q->scalar_type() == times.scalar_type(),
                    "log_scales, q_left, q_right must be contiguous [N,4] of times' dtype");
    std::vector<uint8_t> keep(static_cast<size_t>(N));
    AT_DISPATCH_FLOATING_TYPES(times.scalar_type(), "dshgs_slice4d_cull", [&] {
        slice4d_cull_cpu<scalar_t>(times.data_ptr<scalar_t>(), times.stride(0),
                                   log_scales.data_ptr<scalar_t>(), q_left.data_ptr<scalar_t>(),
                                   q_right.data_ptr<scalar_t>(), N, t, min_std * min_std, cull,
                                   keep.data(), num_threads());
    });
    int64_t K = 0;
    for (int64_t n = 0; n < N; ++n) K += keep[n];
    auto out = torch::empty({K}, times.options().dtype(torch::kInt64));
    int64_t* o = out.data_ptr<int64_t>();
    for (int64_t n = 0, k = 0; n < N; ++n)
        if (keep[n]) o[k++] = n;
    return out;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
    m.def("forward", &forward, "tile-based Gaussian compositing (forward)");
    m.def("backward", &backward, "tile-based Gaussian compositing (backward)");
    m.def("project_forward", &project_forward, "EWA projection (forward)");
    m.def("project_backward", &project_backward, "EWA projection (backward)");
    m.def("covar_forward", &covar_forward, "covariance from quaternion and scale (forward)");
    m.def("covar_backward", &covar_backward, "covariance from quaternion and scale (backward)");
    m.def("blur_separable", &blur_separable, "separable zero-padded blur of [..., H, W] planes");
    m.def("slice4d_forward", &slice4d_forward, "4D Gaussians sliced at time t (forward)");
    m.def("slice4d_backward", &slice4d_backward, "4D Gaussians sliced at time t (backward)");
    m.def("slice4d_cull", &slice4d_cull, "indices of the 4D Gaussians with p(t) >= cull");
}
