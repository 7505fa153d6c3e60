"""Export SAM2's image encoder and prompt/mask decoder to the ONNX files the `sam2-onnx` backend
reads (names and shapes: stages/01_sam2/README.md). Needs the `sam2` package, torch and a local
checkpoint; it has NOT been run in this repository (no checkpoint here): check its output with
`python -c "from dshgs.masks.sam2_onnx import OnnxPredictor; OnnxPredictor('enc.onnx', 'dec.onnx')"`.

    python tools/export_sam2_onnx.py --checkpoint sam2.1_hiera_tiny.pt \
        --config configs/sam2.1/sam2.1_hiera_t.yaml --out models/
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch
from torch import nn


class Encoder(nn.Module):
    """image [1,3,S,S] -> image_embed [1,256,S/16,S/16], high_res_feats_0/1 (decoder-projected)."""

    def __init__(self, model):
        super().__init__()
        self.m = model

    def forward(self, image):
        out = self.m.image_encoder(image)
        fpn = out["backbone_fpn"]
        fpn[0] = self.m.sam_mask_decoder.conv_s0(fpn[0])
        fpn[1] = self.m.sam_mask_decoder.conv_s1(fpn[1])
        out["backbone_fpn"] = fpn
        _, feats, _, _ = self.m._prepare_backbone_features(out)
        if self.m.directly_add_no_mem_embed:
            feats[-1] = feats[-1] + self.m.no_mem_embed
        sizes = [(s // 4, s // 4) for s in (image.shape[-1], image.shape[-1] // 2, image.shape[-1] // 4)]
        f = [x.permute(1, 2, 0).reshape(1, -1, *hw) for x, hw in zip(feats[::-1], sizes[::-1])][::-1]
        return f[2], f[0], f[1]  # image_embed, high_res_feats_0, high_res_feats_1


class Decoder(nn.Module):
    """Prompts -> masks [B,M,S/4,S/4] low-res logits, iou_predictions [B,M]."""

    def __init__(self, model, multimask=True):
        super().__init__()
        self.m, self.multimask = model, multimask

    def forward(self, image_embed, high_res_feats_0, high_res_feats_1, point_coords, point_labels,
                mask_input, has_mask_input):
        pe = self.m.sam_prompt_encoder
        sparse = pe._embed_points(point_coords, point_labels, pad=False)
        dense = has_mask_input.reshape(-1, 1, 1, 1) * pe.mask_downscaling(mask_input) + \
            (1 - has_mask_input.reshape(-1, 1, 1, 1)) * pe.no_mask_embed.weight.reshape(1, -1, 1, 1)
        masks, iou, _, _ = self.m.sam_mask_decoder(
            image_embeddings=image_embed, image_pe=pe.get_dense_pe(), sparse_prompt_embeddings=sparse,
            dense_prompt_embeddings=dense, multimask_output=self.multimask, repeat_image=True,
            high_res_features=[high_res_feats_0, high_res_feats_1])
        return masks, iou


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--config", required=True)
    ap.add_argument("--out", default="models")
    ap.add_argument("--opset", type=int, default=17)
    a = ap.parse_args(argv)
    from sam2.build_sam import build_sam2

    model = build_sam2(a.config, a.checkpoint, device="cpu").eval()
    S = model.image_size
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    img = torch.randn(1, 3, S, S)
    enc = Encoder(model)
    with torch.no_grad():
        emb, f0, f1 = enc(img)
    torch.onnx.export(enc, (img,), out / "sam2_encoder.onnx", input_names=["image"],
                      output_names=["image_embed", "high_res_feats_0", "high_res_feats_1"], opset_version=a.opset)
    B, N = 2, 3
    args = (emb, f0, f1, torch.rand(B, N, 2) * S, torch.ones(B, N), torch.zeros(B, 1, S // 4, S // 4),
            torch.zeros(B))
    dyn = {"point_coords": {0: "B", 1: "N"}, "point_labels": {0: "B", 1: "N"}, "mask_input": {0: "B"},
           "has_mask_input": {0: "B"}, "masks": {0: "B"}, "iou_predictions": {0: "B"}}
    torch.onnx.export(Decoder(model), args, out / "sam2_decoder.onnx",
                      input_names=["image_embed", "high_res_feats_0", "high_res_feats_1", "point_coords",
                                   "point_labels", "mask_input", "has_mask_input"],
                      output_names=["masks", "iou_predictions"], dynamic_axes=dyn, opset_version=a.opset)
    print(f"wrote {out / 'sam2_encoder.onnx'} and {out / 'sam2_decoder.onnx'}")


if __name__ == "__main__":
    main()
