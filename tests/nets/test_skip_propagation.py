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
