"""cpu backend (compiled kernel and PyTorch fallback) against the dense float64 reference.

Fresh random scenes every run (seed from the clock, printed on failure); a scene where
some alpha or transmittance lies within 2e-5 (relative, float32 runs) of a 1/255, 0.99 or 1e-4
threshold is redrawn, because float32 and float64 may legitimately decide differently
there.
"""
from __future__ import annotations

import os

import pytest
import torch

from dshgs.raster.sh import eval_sh
from dshgs.raster import cpu_ext, rasterize
from raster_reference import project_one, quat_scale_covar, render_reference

IMPLS = ["cpp", "torch"]
W, H = 40, 30


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


@pytest.fixture(params=IMPLS)
def impl(request, monkeypatch):
    if request.param == "cpp" and cpu_ext.load() is None:
        pytest.fail(f"compiled kernel did not build: {cpu_ext.failure_reason()}")
    monkeypatch.setenv("DSHGS_RASTER", request.param)
    return request.param


def random_scene(seed: int, N: int = 60, C: int = 2):
    g = torch.Generator().manual_seed(seed)
    d = torch.float64
    means = torch.randn(N, 3, generator=g, dtype=d) * 0.6
    quats = torch.randn(N, 4, generator=g, dtype=d)
    scales = torch.exp(torch.randn(N, 3, generator=g, dtype=d) * 0.5 - 2.3)
    opac = torch.sigmoid(torch.randn(N, generator=g, dtype=d) * 1.5)
    colors = torch.rand(N, 3, generator=g, dtype=d)
    sh = torch.randn(N, 16, 3, generator=g, dtype=d) * 0.3
    viewmats, Ks = [], []
    for c in range(C):
        ang = 0.3 * (torch.rand(1, generator=g, dtype=d).item() - 0.5)
        R = torch.tensor([[torch.cos(torch.tensor(ang)), 0, torch.sin(torch.tensor(ang))],
                          [0, 1, 0],
                          [-torch.sin(torch.tensor(ang)), 0, torch.cos(torch.tensor(ang))]], dtype=d)
        vm = torch.eye(4, dtype=d)
        vm[:3, :3] = R
        vm[:3, 3] = torch.tensor([0.1 * c, -0.05 * c, 3.0], dtype=d)
        viewmats.append(vm)
        f = 35.0 + 10 * c
        Ks.append(torch.tensor([[f, 0, W / 2 + 1.3 * c], [0, f * 1.1, H / 2 - 0.7], [0, 0, 1]], dtype=d))
    return dict(means=means, quats=quats, scales=scales, opacities=opac, colors=colors, sh=sh,
                viewmats=torch.stack(viewmats), Ks=torch.stack(Ks))


def rel(a, b):
    return ((a.double() - b.double()).norm() / b.double().norm().clamp_min(1e-30)).item()


def run_case(dtype, use_sh=False, use_covars=False, mode="RGB", min_margin=None, seed=None):
    """Renders with ours and the reference; returns (errors dict, seed)."""
    # A fixed seed, so a failure reproduces and a pass cannot depend on the clock;
    # DSHGS_RASTER_SEED=N explores other scenes (the message names the seed that failed).
    base = int(os.environ.get("DSHGS_RASTER_SEED", "20261216")) if seed is None else seed
    if min_margin is None:  # float32 decides thresholds to ~1e-6 relative
        min_margin = 2e-5 if dtype == torch.float32 else 1e-9
    for attempt in range(30):
        seed = base + attempt
        sc = random_scene(seed)
        C = sc["viewmats"].shape[0]
        names = ["means", "opacities"] + (["covars"] if use_covars else ["quats", "scales"])
        names += ["sh" if use_sh else "colors"]
        if use_covars:
            sc["covars"] = quat_scale_covar(sc["quats"], sc["scales"])
        ours = {k: sc[k].to(dtype).clone().requires_grad_() for k in names}
        ref = {k: sc[k].clone().requires_grad_() for k in names}
        # reference, per camera
        imgs, alphas, margin = [], [], 1.0
        for c in range(C):
            vm, K = sc["viewmats"][c], sc["Ks"][c]
            cov = ref["covars"] if use_covars else None
            q = None if use_covars else ref["quats"]
            s = None if use_covars else ref["scales"]
            if use_sh:
                campos = torch.linalg.inv(vm)[:3, 3]
                col = torch.clamp_min(eval_sh(3, ref["sh"], ref["means"] - campos) + 0.5, 0.0)
            else:
                col = ref["colors"]
            if mode == "RGB+ED":
                covw = cov if cov is not None else quat_scale_covar(q, s)
                _, _, depth, _ = project_one(ref["means"], covw, vm, K, W, H, 0.01, 1e10, 0.3)
                col = torch.cat([col, depth[:, None]], -1)
            img, acc, info = render_reference(ref["means"], q, s, ref["opacities"], col, vm, K,
                                              W, H, covars=cov)
            if mode == "RGB+ED":
                img = torch.cat([img[..., :3], img[..., 3:] / acc.clamp_min(1e-10)], -1)
            imgs.append(img)
            alphas.append(acc)
            margin = min(margin, info["margin"])
        if margin >= min_margin:
            break
    else:
        pytest.fail(f"no well-conditioned scene found from seed {base}")
    rimg, ralpha = torch.stack(imgs), torch.stack(alphas)
    out, alpha, meta = rasterize(
        ours["means"], ours.get("quats"), ours.get("scales"), ours["opacities"],
        ours["sh"] if use_sh else ours["colors"], sc["viewmats"].to(dtype), sc["Ks"].to(dtype),
        W, H, sh_degree=3 if use_sh else None, covars=ours.get("covars"), render_mode=mode,
        backend="cpu")
    g = torch.Generator().manual_seed(seed + 7)
    w_img = torch.randn(rimg.shape, generator=g, dtype=torch.float64)
    w_a = torch.randn(ralpha.shape, generator=g, dtype=torch.float64)
    ((out * w_img.to(dtype)).sum() + (alpha * w_a.to(dtype)).sum()).backward()
    ((rimg * w_img).sum() + (ralpha * w_a).sum()).backward()
    errs = {"image": rel(out, rimg), "alpha": rel(alpha, ralpha)}
    for k in names:
        errs[k] = rel(ours[k].grad, ref[k].grad)
    assert rimg.abs().sum() > 0 and ralpha.mean() > 0.05, "degenerate scene"
    return errs, seed, meta


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("variant", ["rgb", "sh", "covars", "rgb+ed"])
def test_matches_dense_reference(impl, dtype, variant):
    errs, seed, meta = run_case(dtype, use_sh=variant == "sh", use_covars=variant == "covars",
                                mode="RGB+ED" if variant == "rgb+ed" else "RGB")
    assert meta["backend"] == f"cpu-{impl}"
    tol_img, tol_grad = (1e-10, 1e-9) if dtype == torch.float64 else (1e-5, 1e-4)
    msg = f"seed={seed} impl={impl} dtype={dtype} errors={errs}"
    assert errs["image"] < tol_img and errs["alpha"] < tol_img, msg
    for k, e in errs.items():
        if k not in ("image", "alpha"):
            assert e < tol_grad, msg


def test_means2d_gradient_is_exposed(impl):
    sc = random_scene(3)
    means = sc["means"].float().requires_grad_()
    out, alpha, meta = rasterize(means, sc["quats"].float(), sc["scales"].float(),
                                 sc["opacities"].float(), sc["colors"].float(),
                                 sc["viewmats"].float(), sc["Ks"].float(), W, H)
    out.sum().backward()
    g = meta["means2d"].grad
    assert g is not None and g.shape == (2, 60, 2)
    vis = meta["visible"]
    assert g[vis].abs().sum() > 0 and g[~vis].abs().sum() == 0
    assert meta["radii"].shape == (2, 60, 2) and meta["radii"].dtype == torch.int32


def test_background_and_pixel_centre_convention(impl):
    """One small isotropic Gaussian at the principal point (W/2, H/2) of an even-sized
    image sits on the corner shared by the four central pixels: those four are equal,
    and the background shows where alpha is 0."""
    Wd, Hd = 8, 6
    means = torch.tensor([[0.0, 0.0, 2.0]])
    K = torch.tensor([[[20.0, 0, Wd / 2], [0, 20.0, Hd / 2], [0, 0, 1]]])
    out, alpha, _ = rasterize(means, torch.tensor([[1.0, 0, 0, 0]]), torch.full((1, 3), 0.02),
                              torch.tensor([0.9]), torch.tensor([[1.0, 0.0, 0.0]]),
                              torch.eye(4)[None], K, Wd, Hd,
                              backgrounds=torch.tensor([[0.0, 0.0, 1.0]]))
    c = out[0, Hd // 2 - 1:Hd // 2 + 1, Wd // 2 - 1:Wd // 2 + 1, 0]
    assert torch.allclose(c, c[0, 0].expand_as(c), atol=1e-6) and c[0, 0] > 0.1
    # colour + (1 - alpha) * background
    assert torch.allclose(out[0, ..., 2], 1.0 - alpha[0, ..., 0], atol=1e-6)
    assert out[0, 0, 0, 2] == pytest.approx(1.0) and alpha[0, 0, 0, 0] == 0


@pytest.mark.parametrize("threads", [2, 3])
def test_threaded_kernel_agrees_with_one_thread(threads):
    """The suite runs on one thread (conftest: deterministic); the threaded path is checked
    here on purpose: each tile is composited by one thread (forward bit-identical), and the
    backward's per-thread gradient buffers only change the order of float32 sums."""
    if cpu_ext.load() is None:
        pytest.fail(f"compiled kernel did not build: {cpu_ext.failure_reason()}")
    sc = random_scene(11, N=400, C=2)
    names = ("means", "quats", "scales", "opacities", "colors")
    results = []
    for nt in (1, threads):
        torch.set_num_threads(nt)
        leaves = {k: sc[k].float().clone().requires_grad_() for k in names}
        out, alpha, meta = rasterize(*(leaves[k] for k in names), sc["viewmats"].float(), sc["Ks"].float(),
                                     W, H, backend="cpu")
        assert meta["backend"] == "cpu-cpp"
        (out.square().sum() + alpha.sum()).backward()
        results.append((out.detach(), alpha.detach(), {k: v.grad for k, v in leaves.items()}))
    (o1, a1, g1), (o2, a2, g2) = results
    assert torch.equal(o1, o2) and torch.equal(a1, a2)
    for k in names:
        assert g1[k].abs().sum() > 0, k
        assert rel(g2[k], g1[k]) < 1e-5, (k, rel(g2[k], g1[k]))
