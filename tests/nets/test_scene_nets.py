"""Facts about the scene networks: PointNet++ ops against numpy references, VoteNet and shape-prior shapes,
invariances, ONNX Runtime parity, and a shape prior that can fit one cube. Tiny configs only (CPU, < 30 s)."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from model_core.geometry.sampling import ball_query as sampling_ball_query
from model_core.geometry.sampling import farthest_point_sampling, farthest_point_sampling_naive
from model_core.losses.shape_prior import retrieval_loss, sign_loss
from model_core.nets.pointnet2 import ball_query, gather_features, three_nn_interpolate
from model_core.nets.shape_prior import ShapePrior, ShapePriorConfig
from model_core.nets.votenet import VoteNet, VoteNetConfig, VoteNetOutput

TINY = VoteNetConfig(
    sa_points=(64, 32, 16, 8),
    sa_radii=(0.3, 0.5, 0.8, 1.2),
    sa_samples=(16, 8, 8, 8),
    sa_mlps=((8, 8, 16), (16, 16, 16), (16, 16, 16), (16, 16, 16)),
    fp_mlps=((16, 16), (16, 16)),
    num_proposals=16,
    agg_mlp=(16, 16),
    head_width=16,
    query_chunk=24,  # SA1's 64 centres in 3 chunks
)
TINY_PRIOR = ShapePriorConfig(c_dim=16, encoder_hidden=32, decoder_hidden=32)


def _ball_query_reference(xyz: np.ndarray, centres: np.ndarray, radius: float, k: int) -> np.ndarray:
    """Brute force, float64: first k indices with d <= radius, padded with the first hit; empty ball -> 0 (CUDA)."""
    out = np.empty((len(centres), k), dtype=np.int64)
    for i, c in enumerate(centres):
        d = np.linalg.norm(xyz - c, axis=1)
        hits = np.flatnonzero(d <= radius)[:k]
        if len(hits) == 0:
            hits = np.array([0])
        out[i] = np.concatenate([hits, np.full(k - len(hits), hits[0])])
    return out


def _scene(n: int, seed: int, cfg: VoteNetConfig = TINY) -> tuple[torch.Tensor, torch.Tensor]:
    """A random 'room' (N, 4) = xyz + height, and the first M1 FPS indices, batched as (1, N, 4), (1, M1)."""
    rng = np.random.default_rng(seed)
    xyz = rng.uniform([0, 0, 0], [3, 3, 1.5], size=(n, 3)).astype(np.float32)
    pts = np.concatenate([xyz, xyz[:, 2:]], axis=1)
    idx = farthest_point_sampling(xyz, cfg.sa_points[0])
    return torch.from_numpy(pts)[None], torch.from_numpy(idx)[None]


def _settle_batch_norm(net: torch.nn.Module, *inputs) -> torch.nn.Module:
    """One train-mode pass so BatchNorm running statistics are not the identity, then eval mode."""
    with torch.no_grad():
        net.train()(*inputs)
    return net.eval()


# ---------------------------------------------------------------------------------------------- PointNet++ ops


@pytest.mark.parametrize("nearest", [False, True], ids=["first-by-index", "nearest"])
@pytest.mark.parametrize(("n", "m", "radius", "k", "chunk"), [(200, 37, 0.25, 8, 16), (30, 10, 0.6, 40, 256)])
def test_ball_query_matches_brute_force(n, m, radius, k, chunk, nearest):
    rng = np.random.default_rng(n)
    xyz = rng.uniform(0, 1, (n, 3))
    centres = np.concatenate([xyz[: m - 1], [[5.0, 5.0, 5.0]]])  # the last ball is empty
    d = np.linalg.norm(centres[:, None] - xyz[None], axis=2)
    assert np.abs(d - radius).min() > 1e-5  # no pair so close to the radius that float32 could flip it
    # nearest mode is geometry.sampling.ball_query (cKDTree): k nearest inside, empty ball -> nearest point
    ref = sampling_ball_query(centres, xyz, radius, k) if nearest else _ball_query_reference(xyz, centres, radius, k)
    t = lambda a: torch.tensor(a[None], dtype=torch.float32)  # noqa: E731
    got = ball_query(t(xyz), t(centres), radius, k, chunk=chunk, nearest=nearest)
    assert got.shape == (1, m, k) and got.dtype == torch.int64
    np.testing.assert_array_equal(got[0].numpy(), ref)


def test_ball_query_point_on_the_radius_counts():
    xyz = torch.tensor([[[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [1.0, 0.0, 0.0]]])  # exact in float32, also centred
    assert ball_query(xyz, xyz[:, :1], radius=0.5, k=4)[0, 0].tolist() == [0, 1, 0, 0]
    assert ball_query(xyz, xyz[:, 2:], radius=0.5, k=4)[0, 0].tolist() == [1, 2, 1, 1]
    assert ball_query(xyz, xyz[:, 2:], radius=0.5, k=4, nearest=True)[0, 0].tolist() == [2, 1, 2, 2]


def test_three_nn_interpolation_matches_numpy():
    rng = np.random.default_rng(1)
    known, unknown = rng.normal(size=(40, 3)), rng.normal(size=(25, 3))
    unknown[:5] = known[:5]  # coincident points take that point's feature
    feat = rng.normal(size=(6, 40))
    d = np.linalg.norm(unknown[:, None] - known[None], axis=2)
    nn3 = np.argsort(d, axis=1)[:, :3]
    w = 1.0 / (np.take_along_axis(d, nn3, axis=1) + 1e-8)
    w /= w.sum(axis=1, keepdims=True)
    ref = (feat[:, nn3] * w[None]).sum(-1)  # (C, N)
    t = lambda a: torch.tensor(a[None], dtype=torch.float32)  # noqa: E731
    got = three_nn_interpolate(t(unknown), t(known), t(feat))[0].numpy()
    np.testing.assert_allclose(got, ref, atol=1e-5)
    np.testing.assert_allclose(got[:, :5], feat[:, :5], atol=1e-5)


def test_gather_features_picks_columns():
    feat = torch.arange(2 * 3 * 5, dtype=torch.float32).reshape(2, 3, 5)
    idx = torch.tensor([[[4, 0], [1, 1]], [[2, 3], [0, 4]]])
    got = gather_features(feat, idx)  # (B, C, M, K)
    assert got.shape == (2, 3, 2, 2)
    assert torch.equal(got[1, 2], feat[1, 2][idx[1]])


def test_fps_of_an_fps_prefix_is_the_prefix():
    """The fact that lets SA2..SA4 take prefixes of the one FPS computed outside the graph."""
    xyz = np.random.default_rng(2).uniform(0, 1, (300, 3))
    idx = farthest_point_sampling_naive(xyz, 64)
    np.testing.assert_array_equal(farthest_point_sampling_naive(xyz[idx], 32), np.arange(32))


# ---------------------------------------------------------------------------------------------- VoteNet


@pytest.mark.parametrize("n", [70, 300])
def test_votenet_output_shapes(n):
    net = VoteNet(TINY).eval()
    pts, idx = _scene(n, seed=n)
    pts2, idx2 = _scene(n, seed=n + 1)
    with torch.no_grad():
        out = net(torch.cat([pts, pts2]), torch.cat([idx, idx2]))
    assert isinstance(out, VoteNetOutput)
    s, p, nh, nc = TINY.sa_points[1], TINY.num_proposals, TINY.num_heading_bins, TINY.num_classes
    expected = {
        "seed_xyz": (2, s, 3), "vote_xyz": (2, s, 3), "proposal_xyz": (2, p, 3), "objectness": (2, p, 2),
        "center": (2, p, 3), "heading_scores": (2, p, nh), "heading_residuals": (2, p, nh),
        "size_scores": (2, p, nc), "size_residuals": (2, p, nc, 3), "sem_scores": (2, p, nc),
    }  # fmt: skip
    assert {k: tuple(v.shape) for k, v in out._asdict().items()} == expected
    assert all(torch.isfinite(v).all() for v in out)
    torch.testing.assert_close(out.seed_xyz[0], pts[0, idx[0, :s], :3])  # seeds = the FPS prefix
    torch.testing.assert_close(out.proposal_xyz, out.vote_xyz[:, :p])  # 'seed_fps' proposals


def _assert_order_invariant(cfg: VoteNetConfig, n: int) -> None:
    net = _settle_batch_norm(VoteNet(cfg), *_scene(n, seed=3, cfg=cfg))
    pts, idx = _scene(n, seed=4, cfg=cfg)
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(0))
    inverse = torch.argsort(perm)  # new position of each old point
    with torch.no_grad():
        ref = net(pts, idx)
        got = net(pts[:, perm], inverse[idx])  # the same points and the same FPS centres, in another order
    for a, b in zip(ref, got, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=0)


def test_votenet_is_invariant_to_input_order_when_balls_are_not_truncated():
    """First-k-by-index grouping depends on the order only when a ball holds more than k points."""
    n = 40  # every ball can hold all its reference points: 40 inputs, then 32, 16, 8 centres and 16 votes
    _assert_order_invariant(
        replace(TINY, sa_points=(32, 16, 8, 4), sa_samples=(n, 32, 16, 8), num_proposals=8, agg_samples=16), n
    )


def test_votenet_with_nearest_grouping_is_invariant_to_input_order():
    _assert_order_invariant(replace(TINY, nearest_in_ball=True), 300)


def test_votenet_config_round_trip_and_checkpoint():
    net = VoteNet(TINY)
    d = json.loads(json.dumps(net.config_dict()))
    assert d["arch"] == "votenet" and VoteNetConfig.from_dict(d) == TINY
    clone = VoteNet(VoteNetConfig.from_dict(d))
    clone.load_state_dict(net.state_dict())
    pts, idx = _scene(100, seed=5)
    with torch.no_grad():
        torch.testing.assert_close(clone.eval()(pts, idx).center, net.eval()(pts, idx).center)


def test_votenet_config_rejects_bad_layouts():
    with pytest.raises(ValueError, match="num_proposals"):
        VoteNetConfig(num_proposals=2000)
    with pytest.raises(ValueError, match="sa_points"):
        VoteNetConfig(sa_points=(512, 1024, 512, 256))
    assert VoteNetConfig.paper().seed_dim == 256 and VoteNetConfig().seed_dim == 128


def test_votenet_parameter_counts():
    """The default (served) half-width detector has about a quarter of the paper-width one's parameters, as the
    module docstring says: 0.24 M against 0.95 M."""
    def count(cfg):
        return sum(p.numel() for p in VoteNet(cfg).parameters())

    assert round(count(VoteNetConfig()) / 1e6, 2) == 0.24
    assert round(count(VoteNetConfig.paper()) / 1e6, 2) == 0.95


def test_votenet_bad_inputs_are_a_value_error_naming_them():
    """Wrong shapes or dtypes fail at once, naming the argument; a short fps_idx used to run silently with fewer
    proposals than the configuration's (every SA layer takes a prefix of it)."""
    net = VoteNet(TINY).eval()
    pts, idx = _scene(100, seed=0)
    m1 = TINY.sa_points[0]
    cases = [
        ((pts[0], idx), r"points: expected shape \(B, N >= 1, 4\), got \(100, 4\)"),
        ((pts[..., :3], idx), r"points: expected shape \(B, N >= 1, 4\), got \(1, 100, 3\)"),  # no height
        ((pts[:, :0], idx), r"points: expected shape .* got \(1, 0, 4\)"),
        ((pts.double(), idx), "points: expected dtype torch.float32"),
        ((pts, idx[:, :10]), rf"fps_idx: expected shape \(1, {m1}\), got \(1, 10\)"),
        ((pts, idx.repeat(2, 1)), rf"fps_idx: expected shape \(1, {m1}\), got \(2, {m1}\)"),
        ((pts, idx.float()), "fps_idx: expected dtype torch.int64"),
    ]
    for args, message in cases:
        with pytest.raises(ValueError, match=message):
            net(*args)


def test_shape_prior_bad_inputs_are_a_value_error_naming_them():
    """A z of another batch size used to broadcast silently against the queries."""
    prior = ShapePrior(TINY_PRIOR).eval()
    surface, queries = torch.rand(2, 50, 3) - 0.5, torch.rand(2, 20, 3) - 0.5
    with torch.no_grad():
        z, _ = prior(surface, queries)
        with pytest.raises(ValueError, match=r"z: expected shape \(1, 16\)"):
            prior.decoder(queries[:1], z)
        with pytest.raises(ValueError, match="queries: expected batch size 2"):
            prior(surface, queries[:1])
        with pytest.raises(ValueError, match=r"surface: expected shape .* got \(50, 3\)"):
            prior(surface[0], queries)
        with pytest.raises(ValueError, match=r"points: expected shape .* got \(2, 0, 3\)"):
            prior.encoder(surface[:, :0])
        with pytest.raises(ValueError, match="queries: expected dtype torch.float32"):
            prior.decoder(queries.double(), z)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # the TorchScript exporter, as in export/completion.py
@pytest.mark.parametrize("nearest", [False, True], ids=["first-by-index", "nearest"])
def test_votenet_onnx_parity(tmp_path, nearest):
    ort = pytest.importorskip("onnxruntime")
    net = _settle_batch_norm(VoteNet(replace(TINY, nearest_in_ball=nearest)), *_scene(200, seed=6))
    path = tmp_path / "votenet.onnx"
    torch.onnx.export(
        net,
        _scene(150, seed=7),
        str(path),
        input_names=["points", "fps_idx"],
        output_names=list(VoteNetOutput._fields),
        dynamic_axes={"points": {1: "N"}},
        opset_version=17,
        dynamo=False,
    )
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for n in (120, 450):
        pts, idx = _scene(n, seed=n)
        got = session.run(None, {"points": pts.numpy(), "fps_idx": idx.numpy()})
        with torch.no_grad():
            ref = net(pts, idx)
        diff = max(float(np.abs(a - b.numpy()).max()) for a, b in zip(got, ref, strict=True))
        assert diff <= 1e-4, f"N={n}: max abs diff {diff}"


# ---------------------------------------------------------------------------------------------- shape prior


def test_shape_encoder_is_a_set_function():
    enc = ShapePrior(TINY_PRIOR).encoder.eval()
    x = torch.randn(2, 50, 3)
    with torch.no_grad():
        ref = enc(x)
        perm = enc(x[:, torch.randperm(50)])
        dup = enc(torch.cat([x, x[:, :7]], dim=1))
    assert ref.shape == (2, TINY_PRIOR.c_dim)
    torch.testing.assert_close(perm, ref, atol=1e-5, rtol=0)
    torch.testing.assert_close(dup, ref, atol=1e-5, rtol=0)


def test_shape_decoder_is_per_point_in_eval_mode():
    prior = ShapePrior(TINY_PRIOR)
    surface, queries = torch.rand(2, 64, 3) - 0.5, torch.rand(2, 100, 3) - 0.5
    _settle_batch_norm(prior, surface, queries)
    with torch.no_grad():
        z, ref = prior(surface, queries)
        sub = prior.decoder(queries[:, 10:20], z)
    assert ref.shape == (2, 100) and ref.abs().max() <= 1.0
    torch.testing.assert_close(sub, ref[:, 10:20], atol=1e-5, rtol=0)
    assert prior.class_means.shape == (TINY_PRIOR.num_classes, TINY_PRIOR.c_dim)
    assert "class_means" in prior.state_dict()  # carried by the checkpoint
    assert prior.config_dict()["arch"] == "shape_prior"


def test_folded_decoder_computes_the_decoder():
    """Batch norms folded into the convs (the exported graph): the same values for a trained-looking decoder (batch
    statistics settled, gamma/beta depending on z), several z per batch; refused for a residual decoder."""
    prior = ShapePrior(TINY_PRIOR)
    for cbn in [b for blk in prior.decoder.blocks for b in (blk.bn_0, blk.bn_1)] + [prior.decoder.bn]:
        torch.nn.init.normal_(cbn.gamma.weight, std=0.3)
        torch.nn.init.normal_(cbn.beta.weight, std=0.3)
    surface, queries = torch.rand(3, 64, 3) - 0.5, torch.rand(3, 200, 3) - 0.5
    _settle_batch_norm(prior, surface, queries)
    z = torch.randn(3, TINY_PRIOR.c_dim)
    with torch.no_grad():
        ref, got = prior.decoder(queries, z), prior.decoder.forward_folded(queries, z)
    assert ref.std() > 0.05  # the values vary, so agreeing means something
    torch.testing.assert_close(got, ref, atol=1e-5, rtol=0)
    residual = ShapePrior(ShapePriorConfig(c_dim=16, encoder_hidden=32, decoder_hidden=32, decoder_residual=True))
    with pytest.raises(ValueError, match="residual"):
        residual.decoder.forward_folded(queries, z)


def test_cbn_starts_as_plain_batch_norm():
    dec = ShapePrior(TINY_PRIOR).decoder
    cbn = dec.bn
    x, z = torch.randn(3, TINY_PRIOR.decoder_hidden, 20), torch.randn(3, TINY_PRIOR.c_dim)
    torch.testing.assert_close(cbn(x, z), cbn.bn(x))


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_shape_prior_onnx_parity(tmp_path):
    ort = pytest.importorskip("onnxruntime")
    torch.manual_seed(0)
    prior = ShapePrior(TINY_PRIOR)
    for cbn in [b for blk in prior.decoder.blocks for b in (blk.bn_0, blk.bn_1)] + [prior.decoder.bn]:
        torch.nn.init.normal_(cbn.gamma.weight, std=0.3)  # as trained: gamma and beta depend on z (they start at 0,
        torch.nn.init.normal_(cbn.beta.weight, std=0.3)  # when the decoder's output ignores z)
    _settle_batch_norm(prior, torch.rand(4, 64, 3) - 0.5, torch.rand(4, 64, 3) - 0.5)
    enc_path, dec_path = tmp_path / "encoder.onnx", tmp_path / "decoder.onnx"
    common = {"opset_version": 17, "dynamo": False}
    torch.onnx.export(
        prior.encoder,
        (torch.rand(1, 32, 3),),
        str(enc_path),
        input_names=["points"],
        output_names=["z"],
        dynamic_axes={"points": {1: "N"}},
        **common,
    )
    torch.onnx.export(prior.decoder, (torch.rand(1, 32, 3), torch.randn(1, TINY_PRIOR.c_dim)), str(dec_path),
                      input_names=["queries", "z"], output_names=["value"], dynamic_axes={"queries": {1: "M"}},
                      **common)  # fmt: skip
    enc = ort.InferenceSession(str(enc_path), providers=["CPUExecutionProvider"])
    dec = ort.InferenceSession(str(dec_path), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(8)
    for n in (17, 2048):
        x = rng.uniform(-0.5, 0.5, (1, n, 3)).astype(np.float32)
        (z,) = enc.run(None, {"points": x})
        (v,) = dec.run(None, {"queries": x, "z": z})
        with torch.no_grad():
            z_ref = prior.encoder(torch.from_numpy(x))
            v_ref = prior.decoder(torch.from_numpy(x), z_ref)
        assert np.abs(z - z_ref.numpy()).max() <= 1e-4
        assert np.abs(v - v_ref.numpy()).max() <= 1e-4
        assert np.abs(dec.run(None, {"queries": x, "z": z + 1})[0] - v).max() > 1e-2  # the graph reads z


def _cube_samples(seed: int, half: float = 0.3) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Surface points of a cube of half-size ``half`` and uniform queries in [-0.5, 0.5]^3 with their signs."""
    rng = np.random.default_rng(seed)
    surface = rng.uniform(-half, half, (256, 3))
    face = rng.integers(0, 3, 256)
    surface[np.arange(256), face] = rng.choice([-half, half], 256)
    queries = rng.uniform(-0.5, 0.5, (512, 3))
    signs = np.where(np.abs(queries).max(axis=1) < half, -1.0, 1.0)
    f = lambda a: torch.tensor(a[None], dtype=torch.float32)  # noqa: E731
    return f(surface), f(queries), f(signs)


def test_shape_prior_overfits_one_cube():
    torch.manual_seed(0)
    surface, queries, signs = _cube_samples(seed=9)
    prior = ShapePrior(TINY_PRIOR)  # 5 CBN blocks, narrow
    opt = torch.optim.Adam(prior.parameters(), lr=3e-3)
    losses = []
    for _ in range(100):
        _, pred = prior(surface, queries)
        loss = sign_loss(pred, signs)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] / 20, losses[::10]
    with torch.no_grad():
        _, pred = prior.eval()(surface, queries)
    assert (torch.sign(pred) == signs).float().mean() > 0.95  # the running BN statistics have caught up


def test_shape_losses():
    z, target = torch.zeros(2, 4, requires_grad=True), torch.tensor([[1.0, 0, 0, 0], [0, 2.0, 0, 0]])
    loss = retrieval_loss(z, target)
    assert loss.item() == pytest.approx((1 + 4) / 2)
    loss.backward()
    # d/dz of mean_b ||z_b - t_b||^2 is 2 (z - t) / B; with B = 2 that is z - t, here -t (z = 0)
    torch.testing.assert_close(z.grad, (z.detach() - target) * 2 / z.shape[0])
    torch.testing.assert_close(z.grad, -target)
    assert sign_loss(torch.ones(1, 3), torch.ones(1, 3)).item() == 0.0
    with pytest.raises(ValueError, match="z, z_target"):
        retrieval_loss(torch.zeros(2, 4), torch.zeros(2, 5))
    with pytest.raises(ValueError, match="pred, signs"):
        sign_loss(torch.zeros(2, 4), torch.zeros(8))
