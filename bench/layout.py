"""`python -m bench.layout`: how much of "ONNX Runtime vs PyTorch eager" is the way the eager code is written.

The shipped S2U-Net (`models/s2unet.onnx`, its torch module rebuilt as `python -m bench` does) is also computed
*channels-last* (`ChannelsLast`: the same weights, every 1x1 convolution a `F.linear` over the last axis of a
(B, P, r, C) tensor, the group attention as plain batched products with no permutes). Both formulations are timed
in PyTorch eager and, exported, in ONNX Runtime (fp32 and, with `--data`, int8 quantised the way
`python -m export quantize` does), on one 2048-point input, at each thread count, the variants in turn. Prints the
median per variant (ms) and the eager / ONNX Runtime ratios. Results: docs/performance.md.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from bench._cli import at_least
from model_core.nets.s2unet import S2UNet


def _linear(x: torch.Tensor, layer: nn.Module) -> torch.Tensor:
    """A 1x1 convolution (or linear layer) applied over the last axis of x (..., C_in) -> (..., C_out)."""
    return F.linear(x, layer.weight.reshape(layer.weight.shape[0], -1), layer.bias)


class ChannelsLast(nn.Module):
    """`net` (an S2U-Net of the paper's layout, optionally with the refinement and head-context branches)
    computed with features last; same weights, same outputs (tests/bench/test_layout.py)."""

    def __init__(self, net: S2UNet) -> None:
        super().__init__()
        extra = {k: getattr(net.cfg, k) for k in ("fold_head", "local_input", "thickness") if getattr(net.cfg, k)}
        if extra:
            raise ValueError(f"net: expected an S2U-Net without fold_head, local_input or thickness, got {extra}")
        self.net = net

    def forward(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        n, cfg = self.net, self.net.cfg
        feature = self._encode(points)  # (B, latent)
        coarse = n.coarse(feature)  # (B, P, 3)
        feat = self._coarse_features(coarse, feature)  # (B, P, C)
        seeds = coarse
        seeds_feat = torch.cat([seeds, feat], dim=2)  # (B, P, 3 + C)
        if n.refine is not None:
            r = n.refine
            x = torch.relu(_linear(seeds_feat, r.local) + r.glob(feature).unsqueeze(1))
            seeds = seeds + _linear(torch.relu(_linear(x, r.hidden)), r.out)
        ex = n.expand
        low = torch.relu(_linear(feat, ex.pre[0]))  # (B, P, C)
        h0 = self._up(ex.up0, low)  # (B, P, r, C)
        h = h0 + self._up(ex.up1, self._down(ex.down, h0) - low)
        hidden = _linear(h, n.head[0])  # (B, P, r, 64)
        if n.context is not None:
            cx = n.context
            x = torch.relu(_linear(torch.cat([seeds, feat], dim=2), cx.local) + cx.glob(feature).unsqueeze(1))
            hidden = hidden + _linear(x, cx.out).unsqueeze(2)
        raw = _linear(torch.relu(hidden), n.head[2])  # (B, P, r, 3)
        dense = seeds.unsqueeze(2) + cfg.offset_scale * torch.tanh(raw)
        return coarse, dense.reshape(points.shape[0], -1, 3)

    def _encode(self, points: torch.Tensor) -> torch.Tensor:
        e = self.net.encoder
        f = _linear(torch.relu(_linear(points, e.mlp1[0])), e.mlp1[2])  # (B, N, 256)
        g = f.max(dim=1, keepdim=True).values  # (B, 1, 256)
        w = e.mlp2[0].weight[:, :, 0]
        h = F.linear(f, w[:, :256], e.mlp2[0].bias) + F.linear(g, w[:, 256:])
        return _linear(torch.relu(h), e.mlp2[2]).max(dim=1).values

    def _coarse_features(self, coarse: torch.Tensor, feature: torch.Tensor) -> torch.Tensor:
        cf, c, b = self.net.features, self.net.cfg.channels, coarse.shape[0]
        idx = torch.cdist(coarse, coarse).topk(cf.k, dim=2, largest=False).indices  # (B, P, K)
        nbrs = torch.gather(coarse, 1, idx.reshape(b, -1, 1).expand(-1, -1, 3)).view(b, -1, cf.k, 3)
        centre = coarse.unsqueeze(2).expand_as(nbrs)
        edge = torch.cat([centre, nbrs - centre], dim=3)  # (B, P, K, 6)
        local = _linear(torch.relu(_linear(edge, cf.edge[0])), cf.edge[2]).max(dim=2).values  # (B, P, C)
        w = cf.fuse[0].weight[:, :, 0]  # on [xyz | projected global | local]
        x = (F.linear(coarse, w[:, :3], cf.fuse[0].bias) + F.linear(local, w[:, 3 + 2 * c:])
             + F.linear(cf.global_proj(feature), w[:, 3:3 + 2 * c]).unsqueeze(1))
        return torch.relu(_linear(torch.relu(x), cf.fuse[2]))

    @staticmethod
    def _up(u: nn.Module, feat: torch.Tensor) -> torch.Tensor:
        c = feat.shape[2]
        w = u.mix[0].weight[:, :, 0]
        per_copy = (w[:, c:] @ u.codes).t()  # (r, C)
        x = torch.relu(F.linear(feat, w[:, :c], u.mix[0].bias).unsqueeze(2) + per_copy)  # (B, P, r, C)
        a = u.attention
        beta = torch.softmax(_linear(x, a.g) @ _linear(x, a.f).transpose(2, 3), dim=-1)  # (B, P, r, r)
        x = a.gamma * (beta @ _linear(x, a.h)) + x
        return torch.relu(_linear(torch.relu(_linear(x, u.out[0])), u.out[2]))

    @staticmethod
    def _down(d: nn.Module, dense: torch.Tensor) -> torch.Tensor:
        b, p, r, c = dense.shape  # channel j*C + k of the regrouped feature is channel k of copy j
        x = torch.relu(_linear(dense.reshape(b, p, r * c), d.reduce[0]))
        return d.reduce[3](_linear(x, d.reduce[2]))


def main(argv: list[str] | None = None) -> int:
    import onnxruntime as ort

    from bench.model import _ort_session, time_interleaved, torch_module
    from export.completion import export_onnx
    from model_core.pipelines.manifest import sha256_file

    p = argparse.ArgumentParser(prog="python -m bench.layout", description=__doc__.splitlines()[0])
    p.add_argument("--models-dir", default="models")
    p.add_argument("--data", default=None, help="cars dataset: also quantise the channels-last graph (its train split)")
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--points", type=int, default=2048)
    p.add_argument("--keep", default=None, metavar="DIR", help="write the channels-last graphs there (else a temp dir)")
    a = p.parse_args(argv)
    at_least(p, a, threads=1, runs=1, points=1)
    models = Path(a.models_dir)
    manifest = json.loads((models / "manifest.json").read_text())
    entry = manifest["models"]["s2unet"]
    x = (np.random.default_rng(0).normal(size=(1, a.points, 3)) * [0.25, 0.1, 0.1]).astype(np.float32)
    tx = torch.from_numpy(x)
    net, source, _ = torch_module(entry, models / entry["file"], _ort_session(models / entry["file"], 1), x,
                                  Path("."))
    last = ChannelsLast(net).eval()

    def eager(m: nn.Module):
        def run() -> None:
            with torch.inference_mode():
                m(tx)
        return run

    with tempfile.TemporaryDirectory() as scratch, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tmp = Path(a.keep or scratch)
        tmp.mkdir(parents=True, exist_ok=True)
        files = {"fp32": models / entry["file"], "channels-last fp32": export_onnx(last, tmp / "s2unet.onnx")}
        if "s2unet_int8" in manifest["models"]:
            files["int8"] = models / manifest["models"]["s2unet_int8"]["file"]
        if a.data:
            from export.quantize import calibration_inputs, quantize_completion

            (tmp / "manifest.json").write_text(json.dumps({"models": {"s2unet": {
                **entry, "file": "s2unet.onnx", "sha256": sha256_file(tmp / "s2unet.onnx")}}}))
            quantize_completion(tmp, calibration_inputs(a.data, 64), "s2unet")
            files["channels-last int8"] = tmp / "s2unet_int8.onnx"
        with torch.inference_mode():
            ref = net(tx)[1].numpy()
        print(f"weights: {source}; ORT {ort.__version__}, torch {torch.__version__}, {a.points} points")
        for threads in a.threads:
            torch.set_num_threads(threads)
            sessions = {k: _ort_session(f, threads) for k, f in files.items()}
            diff = float(np.abs(sessions["channels-last fp32"].run(["dense"], {"points": x})[0] - ref).max())
            fns = {f"ORT {k}": (lambda s=s: s.run(None, {"points": x})) for k, s in sessions.items()}
            fns.update({"eager": eager(net), "eager channels-last": eager(last)})
            t = {k: float(np.median(v)) for k, v in time_interleaved(fns, a.runs).items()}
            print(f"\n{threads} thread(s), {a.runs} rounds; channels-last ORT vs the module: max |diff| {diff:.1e}")
            for k, v in t.items():
                ratios = "  ".join(f"{e} / this {t[e] / v:.2f}" for e in ("eager", "eager channels-last"))
                print(f"  {k:24s} {v:7.1f} ms   {ratios}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
