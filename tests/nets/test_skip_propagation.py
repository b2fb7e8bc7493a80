"""Facts about the skip-propagation encoder: with the prior's point branch loaded it equals the prior's encoder
(the feature projections start at zero), and the proposal feature then changes the embedding once trained."""

from __future__ import annotations

import torch

from model_core.nets.shape_prior import ResPointNetEncoder
from model_core.nets.skip_propagation import SkipPropagationConfig, SkipPropagationEncoder
from model_core.nets.votenet import VoteNet


def test_loaded_point_branch_equals_prior_encoder():
    torch.manual_seed(0)
    prior = ResPointNetEncoder(hidden=16, c_dim=8)
    for p in prior.parameters():  # fc_1 starts at zero; make every weight matter
        torch.nn.init.normal_(p, std=0.1)
    sp = SkipPropagationEncoder(SkipPropagationConfig(feature_dim=5, hidden=16, c_dim=8)).load_point_branch(prior)
    pts, feat = torch.rand(3, 40, 3) - 0.5, torch.randn(3, 5)
    torch.testing.assert_close(sp(pts, feat), prior(pts))
    torch.nn.init.normal_(sp.fc_feat_out.weight)
    assert not torch.allclose(sp(pts, feat), prior(pts))


def test_votenet_forward_with_features_matches_forward():
    from tests.nets.test_scene_nets import TINY, _scene

    torch.manual_seed(0)
    net = VoteNet(TINY).eval()
    pts, idx = _scene(300, 0)
    out, feat = net.forward_with_features(pts, idx)
    for a, b in zip(out, net(pts, idx), strict=True):
        torch.testing.assert_close(a, b)
    assert feat.shape == (1, TINY.agg_mlp[-1], TINY.num_proposals)
    # the features are the ones the box head reads: the head applied to them gives the network's own scores
    # (forward is forward_with_features minus the features, so the loop above alone proves nothing about them)
    raw = net.proposal.head(feat).transpose(1, 2)  # (B, P, D)
    torch.testing.assert_close(raw[..., :2], out.objectness)
    torch.testing.assert_close(raw[..., -TINY.num_classes:], out.sem_scores)
    hooked = []
    handle = net.proposal.head.register_forward_hook(lambda _m, args, _out: hooked.append(args[0]))
    net(pts, idx)
    handle.remove()
    torch.testing.assert_close(hooked[0], feat)


def test_the_box_feature_enters_every_point_as_a_concatenation_would():
    """fc_feat_in adds the projected proposal feature to every point's first layer: the same as one Linear over
    [xyz | feature] per point. (The test above perturbs only the output projection, so it would pass with the
    input one dropped.)"""
    import pytest

    torch.manual_seed(0)
    sp = SkipPropagationEncoder(SkipPropagationConfig(feature_dim=5, hidden=16, c_dim=8))
    for p in sp.parameters():
        torch.nn.init.normal_(p, std=0.3)
    sp.double()  # float64, so that the two summation orders agree to 1e-10
    pts, feat = torch.rand(3, 40, 3, dtype=torch.float64) - 0.5, torch.randn(3, 5, dtype=torch.float64)
    first = torch.nn.Linear(3 + 5, 32, dtype=torch.float64)
    with torch.no_grad():
        first.weight.copy_(torch.cat([sp.fc_pos.weight, sp.fc_feat_in.weight], dim=1))
        first.bias.copy_(sp.fc_pos.bias)
        net = first(torch.cat([pts, feat.unsqueeze(1).expand(-1, 40, -1)], dim=2))  # (B, N, 2H)
        for block in sp.blocks[:-1]:
            net = block(net)
            net = torch.cat([net, net.max(dim=1, keepdim=True).values.expand_as(net)], dim=2)
        net = sp.blocks[-1](net).max(dim=1).values
        expected = sp.fc_c(torch.relu(net)) + sp.fc_feat_out(feat)
        torch.testing.assert_close(sp(pts, feat), expected, atol=1e-10, rtol=0)
        with pytest.raises(ValueError, match=r"features: expected shape \(3, 5\)"):
            sp(pts, feat[:2])
        with pytest.raises(ValueError, match="points: expected shape"):
            sp(pts[0], feat)
