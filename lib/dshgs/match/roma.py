"""RoMa (Edstedt et al., CVPR 2024) dense matcher through the optional `romatch` package
(`pip install -e '.[roma]'`), with local weight files only: its constructors download
from a hub when given no state dict, which must never happen here, so both weight files
are required and checked before anything is imported.

Weights (not on any package registry; fetch them once by hand):
  roma_weights:   roma_outdoor.pth   (github.com/Parskatt/storage/releases, "romatch")
  dinov2_weights: dinov2_vitl14_pretrain.pth (dl.fbaipublicfiles.com/dinov2/dinov2_vitl14/)

Good at: wide baselines, large motion, repeated and weak texture; a learned certainty that
is low on sky, moving water and occlusions; what the paper uses. Bad at: needs ~1.6 GB
of weights and a GPU to be quick (tens of seconds per pair on a CPU), and its certainty
is a learned score, not a geometric check.

Coordinates: RoMa's warp is normalised to [-1, 1] with grid_sample's align_corners=False
meaning (-1 = left edge of the first pixel, +1 = right edge of the last), and its
`to_pixel_coordinates` maps x -> W/2 (x + 1). Pixel c's centre, -1 + (2c + 1)/W, maps to
c + 0.5: already the COLMAP convention, so no shift is added.
"""
from __future__ import annotations

import inspect
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DshgsError
from .base import MatchResult, PairMatcher, grid_centres, grid_shape, to_uint8_rgb

ROMA_URL = "https://github.com/Parskatt/storage/releases/download/romatch/roma_outdoor.pth"
DINOV2_URL = "https://dl.fbaipublicfiles.com/dinov2/dinov2_vitl14/dinov2_vitl14_pretrain.pth"


def check_weights(roma_weights: str, dinov2_weights: str) -> tuple[Path, Path]:
    """Both weight paths, checked to exist; DshgsError naming the param otherwise."""
    out = []
    for key, value, url in (("roma_weights", roma_weights, ROMA_URL),
                            ("dinov2_weights", dinov2_weights, DINOV2_URL)):
        if not value:
            raise DshgsError(f"02_roma.{key} is not set: RoMa needs local weights (download "
                             f"{url} and pass --set 02_roma.{key}=PATH), or use "
                             "--set 02_roma.backend=classical")
        p = Path(value).expanduser()
        if not p.is_file():
            raise DshgsError(f"02_roma.{key}={value}: no such file; download {url} there, "
                             "or use --set 02_roma.backend=classical")
        out.append(p)
    return out[0], out[1]


def romatch_available() -> bool:
    try:
        import romatch  # noqa: F401
    except ImportError:
        return False
    return True


def _accepted(fn, **kwargs) -> dict:
    """The kwargs that `fn` accepts (romatch releases differ in what roma_outdoor takes)."""
    params = inspect.signature(fn).parameters
    if any(p.kind is p.VAR_KEYWORD for p in params.values()):
        return kwargs
    return {k: v for k, v in kwargs.items() if k in params}


@dataclass
class RomaMatcher(PairMatcher):
    """roma_weights, dinov2_weights: local .pth files (required).
    num_matches: matches drawn per pair by RoMa's own `sample()` (certainty-thresholded
                 and balanced by a kernel density estimate).
    coarse_res, upsample_res: RoMa's two working resolutions (square, multiples of 14).
    warp_side:   max side of the stored low-resolution warp grid.
    device:      "cpu" (float32, no custom CUDA correlation) or "cuda" (float16 autocast).
    seed:        torch seed of the sampling when `match` is given none."""

    roma_weights: str = ""
    dinov2_weights: str = ""
    num_matches: int = 5000
    coarse_res: int = 560
    upsample_res: int = 864
    warp_side: int = 128
    device: str = "cpu"
    seed: int = 0
    name: str = "roma"
    dense: bool = True

    def __post_init__(self):
        roma_path, dino_path = check_weights(self.roma_weights, self.dinov2_weights)
        try:
            import romatch
            import torch
        except ImportError as e:
            raise DshgsError("02_roma.backend=roma needs the romatch package "
                             f"({e}); install it with `pip install -e '.[roma]'` or use "
                             "--set 02_roma.backend=classical") from e
        self._torch = torch
        dev = torch.device(self.device)
        cpu = dev.type == "cpu"
        weights = torch.load(roma_path, map_location=dev, weights_only=True)
        dino = torch.load(dino_path, map_location=dev, weights_only=True)
        kwargs = _accepted(romatch.roma_outdoor, coarse_res=self.coarse_res,
                           upsample_res=self.upsample_res,
                           # float32 on the CPU: float16 autocast there is slow or unsupported
                           amp_dtype=torch.float32 if cpu else torch.float16,
                           # the fused correlation is a CUDA extension that may be absent
                           use_custom_corr=False if cpu else True)
        self._model = romatch.roma_outdoor(dev, weights=weights, dinov2_weights=dino, **kwargs)
        self._model.eval()
        self._device = dev

    def match(self, imageA: np.ndarray, imageB: np.ndarray, seed: int | None = None
              ) -> MatchResult:
        from PIL import Image

        torch = self._torch
        a, b = to_uint8_rgb(imageA), to_uint8_rgb(imageB)
        (Ha, Wa), (Hb, Wb) = a.shape[:2], b.shape[:2]
        kw = _accepted(self._model.match, device=self._device)
        with torch.inference_mode():
            warp, cert = self._model.match(Image.fromarray(a), Image.fromarray(b), **kw)
            torch.manual_seed(self.seed if seed is None else seed)
            matches, _ = self._model.sample(warp, cert, num=int(self.num_matches))
            ptsA, ptsB = self._model.to_pixel_coordinates(matches, Ha, Wa, Hb, Wb)
            symmetric = bool(getattr(self._model, "symmetric", False))
            low_warp, low_cert = resample_warp(warp, cert, Ha, Wa, Hb, Wb, self.warp_side,
                                               symmetric)
            # sample() reports thresholded certainties (1 above its sample_thresh); keep
            # the raw score instead, read at each match's A point in the A->B half.
            raw = _bilinear(_half(cert, symmetric)[None, None].float(), matches[:, :2])[0]
        return MatchResult(ptsA.float().cpu().numpy(), ptsB.float().cpu().numpy(),
                           raw.cpu().numpy(), warp=low_warp, warp_certainty=low_cert)


def _half(t, symmetric: bool):
    """The A->B half of a (possibly symmetric, twice as wide) RoMa map [hs, ws(*2), ...]."""
    return t[:, : t.shape[1] // 2] if symmetric else t


def _bilinear(maps, xy_norm):
    """maps [1,C,h,w] sampled at normalised points xy_norm [...,2] -> [C, ...]."""
    import torch.nn.functional as F

    g = xy_norm.reshape(1, 1, -1, 2).float()
    # border padding: a point in the outermost half cell reads that cell, not a blend with 0
    out = F.grid_sample(maps, g, mode="bilinear", padding_mode="border",
                        align_corners=False)[0, :, 0]
    return out.reshape(maps.shape[1], *xy_norm.shape[:-1])


def resample_warp(warp, certainty, Ha: int, Wa: int, Hb: int, Wb: int, warp_side: int,
                  symmetric: bool) -> tuple[np.ndarray, np.ndarray]:
    """RoMa's warp -> our low-resolution warp.

    warp: torch [hs, ws, 4] (A->B), or [hs, 2 ws, 4] when `symmetric` (the model's
    attribute: A->B half first, then B->A), each cell (xA, yA, xB, yB) normalised;
    certainty [hs, ws] or [hs, 2 ws].
    Returns (warp [h,w,2] float32 B pixels (COLMAP) at the centres of `grid_centres(h, w,
    Ha, Wa)`, certainty [h,w] float32), bilinearly sampled from the A->B half."""
    import torch

    to_b = _half(warp, symmetric)[..., 2:4].permute(2, 0, 1)[None].float()  # [1,2,hs,ws]
    c = _half(certainty, symmetric)[None, None].float()                     # [1,1,hs,ws]
    h, w = grid_shape(Ha, Wa, warp_side)
    centres = torch.from_numpy(grid_centres(h, w, Ha, Wa)).float().to(warp.device)
    g = torch.stack([2 * centres[..., 0] / Wa - 1, 2 * centres[..., 1] / Ha - 1], -1)
    xb = _bilinear(to_b, g).permute(1, 2, 0)                                 # [h,w,2]
    cb = _bilinear(c, g)[0]
    px = torch.stack([Wb / 2 * (xb[..., 0] + 1), Hb / 2 * (xb[..., 1] + 1)], -1)
    return px.cpu().numpy().astype(np.float32), cb.cpu().numpy().astype(np.float32)
