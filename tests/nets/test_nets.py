"""Facts about the completion networks: shapes, any input size, permutation invariance, checkpoint round trip."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from model_core.nets.pcn import PCN, PCNConfig, folding_grid
from model_core.nets.s2unet import GroupAttention, S2UNet, S2UNetConfig, grid_codes

SMALL_S2U = S2UNetConfig(num_coarse=32, up_ratio=16, latent=64, channels=16, knn=4)
SMALL_PCN = PCNConfig(num_coarse=32, grid_size=4, latent=64, fold_width=32)


def _small(arch: str) -> S2UNet | PCN:
    """A small network of either kind, its weights fixed by the seed (built in the test, not at collection)."""
    torch.manual_seed(0)
    return (S2UNet(SMALL_S2U) if arch == "s2unet" else PCN(SMALL_PCN)).eval()


@pytest.mark.parametrize("arch", ["s2unet", "pcn"])
@pytest.mark.parametrize("n", [1, 5, 300])
def test_output_shapes_for_any_input_size(arch, n):
    net = _small(arch)
    coarse, fine = net(torch.randn(2, n, 3))
    assert coarse.shape == (2, 32, 3)
    assert fine.shape == (2, 32 * 16, 3)
    assert torch.isfinite(fine).all()


@pytest.mark.parametrize("arch", ["s2unet", "pcn"])
def test_permutation_and_duplication_invariance(arch):
    """Max-pooled encoders see a set: order and duplicated points must not change the output."""
    net = _small(arch)
    x = torch.randn(1, 50, 3)
    with torch.no_grad():
        ref = net.eval()(x)[1]
        perm = net(x[:, torch.randperm(50)])[1]
        dup = net(torch.cat([x, x[:, :10]], dim=1))[1]
    torch.testing.assert_close(perm, ref, atol=1e-5, rtol=0)
    torch.testing.assert_close(dup, ref, atol=1e-5, rtol=0)


def test_coarse_subset_expands_exactly_those_points():
    """Training expands a subset of coarse points; it must equal the same rows of the full expansion."""
    net = S2UNet(SMALL_S2U).eval()
    x = torch.randn(1, 40, 3)
    subset = torch.tensor([3, 7, 20])
    with torch.no_grad():
        _, full = net(x)
        _, part = net(x, subset)
    r = SMALL_S2U.up_ratio
    expected = full.view(1, 32, r, 3)[:, subset].reshape(1, -1, 3)
    torch.testing.assert_close(part, expected, atol=1e-5, rtol=0)


def test_offsets_are_bounded_around_the_coarse_points():
    """offset_scale * tanh per coordinate: even a head whose raw offsets are far beyond 1 (a fresh head's are much
    smaller, so without the large weights this would pass with the tanh removed) keeps every copy in the cube."""
    torch.manual_seed(0)
    net = S2UNet(SMALL_S2U).eval()
    torch.nn.init.normal_(net.head[2].weight, std=10.0)
    with torch.no_grad():
        coarse, dense = net(torch.randn(1, 20, 3))
    r, bound = SMALL_S2U.up_ratio, SMALL_S2U.offset_scale
    offset = dense.view(1, 32, r, 3) - coarse.unsqueeze(2)
    assert offset.abs().max() <= bound + 1e-6
    assert offset.abs().max() > 0.9 * bound  # the raw offsets really were large: the bound is what held them


def test_refine_branch_starts_as_the_network_without_it():
    """A network grown by the refinement branch (zero last layer) computes what it computed before the growth."""
    from dataclasses import replace

    torch.manual_seed(0)
    base = S2UNet(SMALL_S2U).eval()
    grown = S2UNet(replace(SMALL_S2U, refine=32)).eval()
    missing, unexpected = grown.load_state_dict(base.state_dict(), strict=False)
    assert not unexpected and missing and all(k.startswith("refine.") for k in missing)
    x = torch.randn(1, 40, 3)
    with torch.no_grad():
        torch.testing.assert_close(grown(x)[1], base(x)[1], atol=0, rtol=0)
        torch.nn.init.normal_(grown.refine.out.weight, std=0.1)  # once trained, it moves whole patches
        moved = grown(x)[1] - base(x)[1]
    patch = moved.view(32, 16, 3)
    assert moved.abs().max() > 1e-3
    torch.testing.assert_close(patch, patch[:, :1].expand_as(patch))  # one shift shared by a point's copies


@pytest.mark.parametrize(
    ("before", "branch", "name", "subset"),
    [({"refine": 32}, {"head_context": 24}, "context", [1, 9]),
     ({"refine": 32, "head_context": 24}, {"fold_head": 40}, "fold", [3, 30]),
     ({"refine": 32, "head_context": 24}, {"neighbours": 3}, "neighbours", [2, 17, 30])],
    ids=["head-context", "fold-head", "neighbour-attention"],
)
def test_a_patch_shaping_branch_starts_as_the_network_without_it_and_then_reshapes_patches(before, branch, name,
                                                                                          subset):
    """The head-context branch and the folding head (zero last layer) change nothing at the start; trained, they
    change each patch's shape (copies of one coarse point move differently), not only its position, and expanding
    a subset still gives those points' full outputs."""
    from dataclasses import replace

    torch.manual_seed(0)
    base = S2UNet(replace(SMALL_S2U, **before)).eval()
    grown = S2UNet(replace(SMALL_S2U, **before, **branch)).eval()
    missing, unexpected = grown.load_state_dict(base.state_dict(), strict=False)
    assert not unexpected and missing and all(k.startswith(f"{name}.") for k in missing)
    x = torch.randn(1, 40, 3)
    with torch.no_grad():
        torch.testing.assert_close(grown(x)[1], base(x)[1], atol=0, rtol=0)
        torch.nn.init.normal_(getattr(grown, name).out.weight, std=0.5)
        moved = (grown(x)[1] - base(x)[1]).view(32, 16, 3)
        subset = torch.tensor(subset)
        part = grown(x, subset)[1]
        full = grown(x)[1]
    assert (moved - moved.mean(1, keepdim=True)).abs().max() > 1e-4  # not one shift per patch
    torch.testing.assert_close(part, full.view(1, 32, 16, 3)[:, subset].reshape(1, -1, 3), atol=1e-5, rtol=0)


def test_the_observed_points_branch_starts_at_zero_and_takes_any_number_of_points():
    """The observed-points branch (zero output layers) changes nothing at the start. Trained, it works for inputs
    with fewer points than its k (padding with copies ranked last gives what the points repeated give, since both
    max-pools ignore duplicates: 3 points twice are exactly k = 6), moves patches differently (not one shift per
    patch), and expanding a subset still gives those points' full outputs."""
    from dataclasses import replace

    torch.manual_seed(0)
    base = S2UNet(replace(SMALL_S2U, refine=32, head_context=24)).eval()
    grown = S2UNet(replace(SMALL_S2U, refine=32, head_context=24, local_input=24, local_input_k=6)).eval()
    missing, unexpected = grown.load_state_dict(base.state_dict(), strict=False)
    assert not unexpected and missing and all(k.startswith("local.") for k in missing)
    x = torch.randn(1, 40, 3)
    with torch.no_grad():
        torch.testing.assert_close(grown(x)[1], base(x)[1], atol=0, rtol=0)
        for layer in (grown.local.to_feat, grown.local.to_head):
            torch.nn.init.normal_(layer.weight, std=0.5)
        moved = (grown(x)[1] - base(x)[1]).view(32, 16, 3)
        few = torch.randn(1, 3, 3)
        torch.testing.assert_close(grown(few)[1], grown(few.repeat(1, 2, 1))[1], atol=1e-6, rtol=0)
        assert grown(x[:, :1])[1].isfinite().all()
        subset = torch.tensor([2, 17])
        part, full = grown(x, subset)[1], grown(x)[1]
    assert (moved - moved.mean(1, keepdim=True)).abs().max() > 1e-4
    torch.testing.assert_close(part, full.view(1, 32, 16, 3)[:, subset].reshape(1, -1, 3), atol=1e-5, rtol=0)


def test_the_thickness_branch_starts_at_zero_and_then_splits_each_patch_along_its_normal():
    """The thickness branch (zero conv) changes nothing at the start. Given a thickness, every copy moves by the
    same distance, half of them (a checkerboard over the grid) one way and half the other, along the normal of its
    patch: at right angles to the patch's two grid directions."""
    from dataclasses import replace

    from model_core.nets.s2unet import grid_shape

    torch.manual_seed(0)
    cfg = replace(SMALL_S2U, up_ratio=18, refine=32)
    base = S2UNet(cfg).eval()
    grown = S2UNet(replace(cfg, thickness=0.02)).eval()
    missing, unexpected = grown.load_state_dict(base.state_dict(), strict=False)
    assert not unexpected and sorted(missing) == ["thick.scale.bias", "thick.scale.weight"]
    x = torch.randn(1, 40, 3)
    with torch.no_grad():
        torch.testing.assert_close(grown(x)[1], base(x)[1], atol=0, rtol=0)
        torch.nn.init.constant_(grown.thick.scale.bias, 1.0)
        before, after = base(x)[1].view(32, 18, 3), grown(x)[1].view(32, 18, 3)
    shift = after - before
    torch.testing.assert_close(shift.norm(dim=2), torch.full((32, 18), 0.02 * math.tanh(1.0)), atol=1e-5, rtol=0)
    a, b = grid_shape(18)
    sign = grown.thick.sign.view(18)
    assert torch.equal(sign.sum(), torch.tensor(0.0))  # 9 copies each way
    board = sign.view(a, b)  # a checkerboard: grid neighbours have opposite signs
    assert (board[1:] == -board[:-1]).all() and (board[:, 1:] == -board[:, :-1]).all()
    # and the copies really move by their sign: the same side as copy 0 exactly when they share its sign
    side = torch.sign((shift * shift[:, :1]).sum(2))  # (32, 18)
    assert torch.equal(side, (sign * sign[0]).expand(32, 18))
    g = before.view(32, a, b, 3)
    for direction in ((g[:, -1] - g[:, 0]).mean(1), (g[:, :, -1] - g[:, :, 0]).mean(1)):  # (32, 3)
        unit = direction / direction.norm(dim=1, keepdim=True)
        assert (shift * unit[:, None]).sum(2).abs().max() < 1e-5


def test_the_neighbour_attention_trains_on_a_subset_as_it_serves_all_points():
    """In training a subset's neighbours run without gradient: the subset's output still equals the same rows of
    the full expansion (per-sample subsets, train mode), and the gradient reaches the attention through the queries."""
    from dataclasses import replace

    torch.manual_seed(0)
    net = S2UNet(replace(SMALL_S2U, refine=32, neighbours=3))
    torch.nn.init.normal_(net.neighbours.out.weight, std=0.5)
    x = torch.randn(2, 40, 3)
    with torch.no_grad():
        full = net.eval()(x)[1].view(2, 32, 16, 3)
    subset = torch.tensor([[2, 17, 30], [5, 6, 31]])
    part = net.train()(x, subset)[1]
    expected = torch.stack([full[i, subset[i]] for i in range(2)]).reshape(2, -1, 3)
    torch.testing.assert_close(part, expected, atol=1e-5, rtol=0)
    part.sum().backward()
    assert net.neighbours.out.weight.grad.abs().sum() > 0 and net.neighbours.query.weight.grad.abs().sum() > 0


def test_the_neighbour_attention_sees_only_the_patches_it_is_given(monkeypatch):
    """A query patch's term depends on the copies of the key patches its index names and on no other patch; and
    with every key copy at one place, the attended position is exactly that place relative to each query copy."""
    from model_core.nets import s2unet_branches
    from model_core.nets.s2unet import pointwise
    from model_core.nets.s2unet_branches import NeighbourAttention

    torch.manual_seed(0)
    att = NeighbourAttention(c=8, k=2, dim=4, hidden=16, scale=0.5)
    torch.nn.init.normal_(att.out.weight, std=0.5)
    b, p, r = 1, 5, 6
    h, dense, seeds = torch.randn(b, 8, p, r), torch.randn(b, p, r, 3), torch.randn(b, p, 3)
    index = torch.tensor([[[1, 2], [0, 2], [3, 4], [0, 1], [2, 3]]])
    with torch.no_grad():
        out = att(h, dense, seeds, h, dense, index)
        moved = dense.clone()
        moved[:, 4] += 1.0  # as a key, patch 4 is seen by query 2 only (query 4's own copies stay where they were)
        other = att(h, dense, seeds, h, moved, index)
    changed = (out - other).abs().amax(dim=(0, 1, 3)) > 1e-6
    assert changed.tolist() == [False, False, True, False, False]

    seen = {}

    def spy(conv, x):
        if conv is att.mix:
            seen["in"] = x
        return pointwise(conv, x)

    monkeypatch.setattr(s2unet_branches, "pointwise", spy)
    one_place = torch.zeros(b, p, r, 3) + torch.tensor([0.3, -0.2, 0.1])
    with torch.no_grad():
        att(h, dense, seeds, h, one_place, index)
    position = seen["in"][:, -3:].permute(0, 2, 3, 1)  # (B, P, r, 3), the attended position minus the query's
    expected = (one_place - dense) / 0.5
    torch.testing.assert_close(position, expected, atol=1e-5, rtol=0)


def test_widening_the_expansion_keeps_what_the_network_computes_and_lets_the_new_channels_learn():
    """widen_state puts a C = 16 network into a C = 24 one (every branch that reads the expansion's features on):
    the wide network's outputs equal the narrow one's, and one backward pass reaches the new channels (the zero
    weights that read them get a gradient), so training can use them."""
    from dataclasses import replace

    from model_core.nets.s2unet_branches import widen_state

    torch.manual_seed(0)
    cfg = replace(SMALL_S2U, up_ratio=18, refine=32, head_context=16, fold_head=12, local_input=8, thickness=0.02)
    narrow = S2UNet(cfg).eval()
    for p in narrow.parameters():  # the zero-initialised branches too, so every path carries a signal
        torch.nn.init.normal_(p, std=0.1)
    wide = S2UNet(replace(cfg, channels=24)).eval()
    wide.load_state_dict(widen_state(narrow.state_dict(), wide.state_dict(), 16, 24, 18))
    x = torch.randn(1, 40, 3)
    with torch.no_grad():  # in float64, so that the comparison is exact whatever the threads' summation order
        for a, b in zip(narrow.double()(x.double()), wide.double()(x.double()), strict=True):
            torch.testing.assert_close(b, a, atol=1e-12, rtol=0)
    narrow.float(), wide.float()
    wide(x)[1].square().sum().backward()
    new = torch.arange(24) >= 16  # the new channels of a C-wide block
    layouts = {  # name: (its input's layout, its old output units)
        "head.0.weight": (new, 64),  # [feature]
        "expand.down.reduce.0.weight": (new.repeat(18), 32),  # [copy 0 | copy 1 | ...], 2C outputs
        "features.fuse.0.weight": (torch.cat([torch.zeros(3, dtype=torch.bool), torch.arange(48) >= 32, new]), 32),
        # [xyz | 2C | C]
    }
    params = dict(wide.named_parameters())
    for name, (new_cols, old_rows) in layouts.items():
        weight, grad = params[name].detach(), params[name].grad
        assert weight.shape[1] == len(new_cols)
        assert not weight[:old_rows][:, new_cols].any(), name  # the old units read nothing new yet...
        assert grad[:old_rows][:, new_cols].abs().sum() > 0, name  # ...but will after a step
    with pytest.raises(ValueError, match="c_new"):
        widen_state(narrow.state_dict(), wide.state_dict(), 24, 16, 18)


def test_grid_codes_are_distinct_and_in_range():
    codes = grid_codes(18, 0.2)
    assert codes.shape == (2, 18)
    assert len({tuple(c) for c in codes.T.tolist()}) == 18
    assert codes.abs().max() <= 0.2 + 1e-6
    assert folding_grid(4, 0.05).shape == (16, 2)


def test_the_grid_scale_is_a_rescaling_of_the_up_operators_code_weights():
    """The 2-D codes enter only through each up operator's first layer, so a network with the grid k times larger
    and those weights divided by k computes the same function (why a learned grid scale adds nothing)."""
    from dataclasses import replace

    torch.manual_seed(0)
    k = 2.5
    net = S2UNet(SMALL_S2U).eval()
    scaled = S2UNet(replace(SMALL_S2U, grid_scale=SMALL_S2U.grid_scale * k)).eval()
    state = net.state_dict()
    c = SMALL_S2U.channels
    for up in ("expand.up0", "expand.up1"):
        w = state[f"{up}.mix.0.weight"].clone()
        w[:, c:] /= k  # the two code columns of [feature (C) | code (2)]
        state[f"{up}.mix.0.weight"] = w
    scaled.load_state_dict(state)
    x = torch.randn(1, 40, 3)
    with torch.no_grad():
        torch.testing.assert_close(scaled(x)[1], net(x)[1], atol=1e-5, rtol=0)
        scaled.load_state_dict(net.state_dict())  # the larger grid with the weights left as they were
        assert not torch.allclose(scaled(x)[1], net(x)[1], atol=1e-5)


def test_group_attention_starts_as_identity():
    """gamma is initialised to 0, so a fresh attention block passes its input through (SAGAN)."""
    att = GroupAttention(16)
    x = torch.randn(2, 16, 5, 18)  # (B, C, P, r)
    torch.testing.assert_close(att(x), x)


def test_checkpoint_rebuilds_the_same_network(tmp_path):
    from model_core.train.completion import build_model, load_checkpoint

    net = build_model("s2unet", SMALL_S2U)
    torch.save({"model": net.state_dict(), "model_config": net.config_dict(), "step": 3}, tmp_path / "c.pt")
    loaded, ckpt = load_checkpoint(tmp_path / "c.pt")
    x = torch.randn(1, 12, 3)
    with torch.no_grad():
        torch.testing.assert_close(loaded(x)[1], net.eval()(x)[1])
    assert ckpt["step"] == 3


def test_build_model_rejects_unknown_arch():
    from model_core.train.completion import build_model

    with pytest.raises(ValueError, match="arch"):
        build_model("pointnet")


def test_attention_stays_within_each_coarse_points_group():
    """Changing one coarse point's copies must not change any other group's output (no dense M x M map)."""
    att = GroupAttention(16)
    with torch.no_grad():
        att.gamma.fill_(1.0)
        x = torch.randn(1, 16, 6, 18)
        y = x.clone()
        y[:, :, 2] += torch.randn(1, 16, 18)
        a, b = att(x), att(y)
    changed = (a - b).abs().amax(dim=(0, 1, 3)) > 1e-6  # (P,)
    assert changed.tolist() == [False, False, True, False, False, False]


def test_split_linear_layers_equal_the_naive_concatenation():
    """Up/down operators and the encoder split their first linear layer; compare with the naive concat form."""
    from model_core.nets.pcn import PointNetEncoder
    from model_core.nets.s2unet import DownFeature, UpFeature

    torch.manual_seed(0)
    c, r, p = 8, 6, 5
    up = UpFeature(c, r, 0.2)
    feat = torch.randn(2, c, p)
    naive = torch.cat([feat.unsqueeze(3).expand(2, c, p, r), up.codes.view(1, 2, 1, r).expand(2, 2, p, r)], dim=1)
    mixed = torch.relu(torch.nn.functional.conv2d(naive, up.mix[0].weight.unsqueeze(-1), up.mix[0].bias))
    expected = up.out(up.attention(mixed).permute(0, 2, 1, 3).reshape(2 * p, c, r))  # Conv1d over (B*P, C, r)
    torch.testing.assert_close(up(feat), expected.view(2, p, c, r).permute(0, 2, 1, 3), atol=1e-5, rtol=0)

    down = DownFeature(c, r)
    dense = torch.randn(2, c, p, r)
    regrouped = dense.permute(0, 3, 1, 2).reshape(2, r * c, p)  # channel j*C + c = channel c of copy j
    torch.testing.assert_close(down(dense), down.reduce(regrouped), atol=1e-5, rtol=0)

    enc = PointNetEncoder(64)
    pts = torch.randn(2, 30, 3)
    f = enc.mlp1(pts.transpose(1, 2))
    cat = torch.cat([f, f.max(dim=2, keepdim=True).values.expand_as(f)], dim=1)
    torch.testing.assert_close(enc(pts), enc.mlp2(cat).max(dim=2).values, atol=1e-5, rtol=0)


def test_split_folding_layer_equals_the_naive_concatenation():
    """PCN's folding MLP reads [grid (2) | coarse xyz (3) | global (latent)] per fine point; the split form
    (local_in + global_in) must equal one Conv1d over that concatenation, in that order."""
    torch.manual_seed(0)
    fold = PCN(SMALL_PCN).fine.eval()
    b, p, g = 2, SMALL_PCN.num_coarse, SMALL_PCN.grid_size**2
    coarse, feature = torch.randn(b, p, 3), torch.randn(b, SMALL_PCN.latent)
    grid = folding_grid(SMALL_PCN.grid_size, SMALL_PCN.grid_scale)  # (G, 2)
    rows = torch.cat([grid.expand(b, p, g, 2), coarse.unsqueeze(2).expand(b, p, g, 3),
                      feature.view(b, 1, 1, -1).expand(b, p, g, -1)], dim=3).reshape(b, p * g, -1)
    weight = torch.cat([fold.local_in.weight[:, :, 0], fold.global_in.weight], dim=1)  # (w, 5 + latent)
    hidden = rows @ weight.T + fold.local_in.bias  # (B, M, w)
    expected = coarse.repeat_interleave(g, dim=1) + fold.mlp(hidden.transpose(1, 2)).transpose(1, 2)
    with torch.no_grad():
        torch.testing.assert_close(fold(coarse, feature), expected, atol=1e-5, rtol=0)


def test_parameter_counts_are_the_ones_the_docs_quote():
    """docs/completion.md, The networks: PCN 6.9 M; S2U-Net as shipped (refine 512, head context 512) 7.9 M, 7.3 M
    before stage 4, 6.5 M before stage 3; head context 0.59 M; S2U-Net's fine stage proper (per-coarse-point
    features, up-down-up, head) 0.39 M against PCN's folding's 0.79 M."""
    def count(m):
        return sum(p.numel() for p in m.parameters())

    pcn = PCN()
    assert round(count(pcn) / 1e6, 1) == 6.9
    assert round(count(pcn.fine) / 1e6, 2) == 0.79
    shipped = S2UNet(S2UNetConfig(refine=512, head_context=512))
    assert round(count(shipped) / 1e6, 1) == 7.9
    assert round(count(S2UNet(S2UNetConfig(refine=512))) / 1e6, 1) == 7.3
    assert round(count(S2UNet(S2UNetConfig())) / 1e6, 1) == 6.5
    assert round(count(shipped.context) / 1e6, 2) == 0.59
    assert round((count(shipped.features) + count(shipped.expand) + count(shipped.head)) / 1e6, 2) == 0.39


def test_the_up_down_up_unit_is_laid_out_as_documented():
    """Layer by layer (C = 64, r = 18 as shipped): L = 1x1 conv C -> C; each up operator: 1x1 conv on
    [feature | 2-D code] (C + 2 -> C), SAGAN attention (f, g at C/4, h at C, gamma one scalar starting at 0), then
    C -> 2C -> C (PU-GAN's 256 -> 128, scaled); down: r*C -> 2C -> C; head C -> 64 -> 3; no batch norm anywhere in
    either completion network."""
    net = S2UNet(S2UNetConfig(refine=512, head_context=512))
    c, r = 64, 18
    ex = net.expand
    assert (ex.pre[0].in_channels, ex.pre[0].out_channels) == (c, c)
    for up in (ex.up0, ex.up1):
        assert (up.mix[0].in_channels, up.mix[0].out_channels) == (c + 2, c)
        assert up.codes.shape == (2, r) and float(up.codes.abs().max()) == pytest.approx(0.2)
        att = up.attention
        assert (att.f.out_channels, att.g.out_channels, att.h.out_channels) == (c // 4, c // 4, c)
        assert att.gamma.shape == (1,) and att.gamma.detach().item() == 0.0
        assert [(m.in_channels, m.out_channels) for m in up.out if isinstance(m, torch.nn.Conv1d)] == [(c, 2 * c),
                                                                                                      (2 * c, c)]
    assert ex.up0 is not ex.up1 and ex.up0.mix[0].weight is not ex.up1.mix[0].weight  # up' has its own weights
    down = [(m.in_channels, m.out_channels) for m in ex.down.reduce if isinstance(m, torch.nn.Conv1d)]
    assert down == [(r * c, 2 * c), (2 * c, c)]
    assert (net.head[0].in_channels, net.head[0].out_channels, net.head[2].out_channels) == (c, 64, 3)
    for model in (net, PCN()):
        assert not any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in model.modules())


@pytest.mark.parametrize("arch", ["s2unet", "pcn"])
@pytest.mark.parametrize(("points", "message"), [
    (torch.randn(10, 3), r"points: expected shape \(B, N >= 1, 3\), got \(10, 3\)"),
    (torch.randn(1, 10, 2), r"points: expected shape .* got \(1, 10, 2\)"),
    (torch.randn(1, 0, 3), r"points: expected shape \(B, N >= 1, 3\), got \(1, 0, 3\)"),
    (torch.randn(1, 10, 3, dtype=torch.float64), "points: expected dtype torch.float32"),
    ([[[0.0, 0.0, 0.0]]], "points: expected a torch.Tensor"),
], ids=["no-batch", "xy-only", "no-points", "float64", "list"])
def test_bad_points_are_a_value_error_naming_them(arch, points, message):
    with pytest.raises(ValueError, match=message):
        _small(arch)(points)


def test_state_dict_comes_back_from_the_onnx_file_of_a_fresh_network(tmp_path):
    """state_dict_from_onnx on a network as built (not trained): the exporter stores the two equal zero attention
    gammas once (the second becomes an Identity node) and the zero-initialised branch layers as they are; every
    entry of the state dict must still come back, equal. (tests/export draws every weight at random, so no
    initializer is shared there and the Identity path is not exercised.)"""
    import warnings

    pytest.importorskip("onnx")
    import onnx

    from export.completion import export_onnx
    from model_core.nets.onnx_weights import state_dict_from_onnx

    torch.manual_seed(0)
    net = S2UNet(replace(SMALL_S2U, refine=32, head_context=16)).eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation and tracer warnings
        path = export_onnx(net, tmp_path / "m.onnx")
    stored = {i.name for i in onnx.load(str(path)).graph.initializer}
    state = net.state_dict()
    assert set(state) - stored, "expected the exporter to share an initializer (the test would prove nothing)"
    back = state_dict_from_onnx(path, state)
    assert set(back) == set(state)
    for k, t in state.items():
        assert torch.equal(torch.from_numpy(back[k].copy()), t), k
    fresh = S2UNet(replace(SMALL_S2U, refine=32, head_context=16))
    fresh.load_state_dict({k: torch.from_numpy(v.copy()) for k, v in back.items()})
    x = torch.randn(1, 30, 3)
    with torch.no_grad():
        torch.testing.assert_close(fresh.eval()(x)[1], net(x)[1], atol=0, rtol=0)
    with pytest.raises(ValueError, match="onnx_path: no initializer of the right shape"):
        state_dict_from_onnx(path, {**state, "extra.weight": torch.zeros(2)})
