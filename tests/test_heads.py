"""The stacked heads are the members' own arithmetic: a, b and B as each member computes them."""

import numpy as np
import pytest
import torch

from lit_safety.filter.heads import MemberHeads
from lit_safety.methods import create_method


def mixed_members():
    torch.manual_seed(0)
    dims = dict(embed_dim=12, num_cameras=3, control_scale=[2.0, 0.3])
    specs = [
        ("idbf", "a", {}),
        ("idbf", "a", {"alpha": 2.0}),
        ("sablas", "a", {}),  # one group
        ("idbf", "a", {"head": "deeper"}),
        ("dh", "a", {}),
        ("dh", "a", {}),  # two groups
        ("idbf", "b", {"latent": 8}),
        ("dh-logistic", "a", {}),  # stacked with the DHs
        ("idbf", "a", {"blind": True}),  # one at a time
        ("dh-polytope", "a", {}),
        ("dh-polytope", "a", {"rows": 3}),  # two more groups
        ("idbf", "a", {"fusion": "concat", "input_norm": "standard"}),
        ("idbf", "a", {"fusion": "concat", "input_norm": "standard"}),  # a group of two
        ("dh", "a", {"fusion": "concat"}),
        ("dh", "a", {"input_norm": "standard"}),
    ]
    models = [create_method(m, backbone=bb, **dims, **hp).eval() for m, bb, hp in specs]
    for m in models:  # off the initialisation, so that every layer matters
        for p in m.parameters():
            p.data.add_(0.3 * torch.randn_like(p))
        if m.encoder.input_norm == "standard":  # each its own training statistics
            m.encoder.fit_input_stats(torch.randn(50, 3, 12) * 3 + torch.randn(3, 12))
    return models


def test_stacked_heads_match_each_members_encode_and_constraint():
    # in float64, so that a difference is the arithmetic's, not float32 rounding: the perturbed
    # weights make activations large, and in float32 both paths were 1e-2 off float64's answer
    models = [m.double() for m in mixed_members()]
    torch.manual_seed(2)
    batch = {
        "embeddings": {
            "a": torch.randn(7, 4, 3, 12, dtype=torch.float64),
            "b": torch.randn(7, 4, 3, 12, dtype=torch.float64),
        },
        "controls": torch.randn(7, 4, 2, dtype=torch.float64),
    }
    heads = MemberHeads(models)
    assert sorted(len(idx) for idx, _ in heads.groups) == [1, 1, 1, 1, 1, 1, 2, 3, 3]
    assert heads.single == [8]
    got = heads(batch)
    want = MemberHeads(models, stack=False)(batch)
    np.testing.assert_allclose(got.a, want.a, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(got.b, want.b, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(got.barrier, want.barrier, rtol=1e-10, atol=1e-12)
    assert np.isnan(got.barrier[[4, 5, 7, 9, 10]]).all() and not np.isnan(got.barrier[[0, 6]]).any()
    # and the one-at-a-time values are the members' own: K = 3 rows, the most any member has;
    # a member with fewer repeats its last row (the same constraint)
    assert got.a.shape == (15, 7, 3, 2) and got.b.shape == (15, 7, 3)
    x = models[0].encode(batch)[:, -1]
    a0, b0 = models[0].constraint(x)
    for k in range(3):
        np.testing.assert_allclose(want.a[0, :, k], a0.detach().numpy(), rtol=1e-6)
    a9, b9 = models[9].constraints(models[9].encode(batch)[:, -1])
    assert a9.shape == (7, 2, 2)
    np.testing.assert_allclose(want.b[9], b9[:, [0, 1, 1]].detach().numpy(), rtol=1e-6)
    assert not np.allclose(want.b[9, :, 0], want.b[9, :, 1])
    np.testing.assert_allclose(want.barrier[0], models[0].barrier(x).detach().numpy(), rtol=1e-6)


@pytest.mark.parametrize("pool", [[0, 1, 2], [4, 5], [9]])
def test_a_pool_of_one_stack_gives_each_members_values(pool):
    # the recipe's pools stack whole: their arrays are returned as they come, with no assembly
    models = [m.double() for i, m in enumerate(mixed_members()) if i in pool]
    torch.manual_seed(3)
    batch = {
        "embeddings": {"a": torch.randn(4, 4, 3, 12, dtype=torch.float64)},
        "controls": torch.randn(4, 4, 2, dtype=torch.float64),
    }
    heads = MemberHeads(models)
    assert len(heads.groups) == 1 and not heads.single
    got, want = heads(batch), MemberHeads(models, stack=False)(batch)
    assert got.a.shape == want.a.shape and got.b.shape == want.b.shape
    assert got.a.dtype == got.b.dtype == got.barrier.dtype == np.float32  # as the assembly's
    np.testing.assert_allclose(got.a, want.a, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(got.b, want.b, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(got.barrier, want.barrier, rtol=1e-6, atol=1e-7)
    assert np.isnan(got.barrier).all() == (pool != [0, 1, 2])


@pytest.mark.parametrize("window", [1, 5])
def test_a_relu_at_exactly_zero_takes_autograds_derivative(window):
    torch.manual_seed(1)
    m = create_method("idbf", backbone="a", embed_dim=4, num_cameras=2).eval()
    m.barrier_net[0].bias.data.fill_(0.0)
    m.barrier_net[0].weight.data[:5] = 0.0  # 5 hidden units with pre-activation exactly 0
    batch = {
        "embeddings": {"a": torch.randn(3, window, 2, 4)},
        "controls": torch.randn(3, window, 2),
    }
    got, want = MemberHeads([m])(batch), MemberHeads([m], stack=False)(batch)
    np.testing.assert_allclose(got.a, want.a, rtol=1e-4, atol=1e-6)


def test_a_sliding_window_encodes_each_frame_once_to_the_same_bits(monkeypatch):
    from lit_safety.filter.safety_filter import SafetyFilter
    from lit_safety.filter.stacked import StackedGroup
    from lit_safety.filter.wrapper import OnlineFilter

    models = [m for m in mixed_members() if m.hparams.backbone == "a"]
    g = torch.Generator().manual_seed(5)
    frames = [{"a": 2 * torch.randn(3, 12, generator=g)} for _ in range(12)]
    u_refs = 2 * torch.randn(12, 2, generator=g).numpy()
    bounds, window = ([-3.0, -0.5], [3.0, 0.5]), 4
    flt = lambda: SafetyFilter(models, bounds, "majority", margin=-1.0)  # noqa: E731
    online = OnlineFilter(flt(), frames.__getitem__, window)
    plain = flt()  # given no frame keys: every frame of each window encoded
    calls = []
    real = StackedGroup.frame_features
    monkeypatch.setattr(
        StackedGroup, "frame_features", lambda self, e: calls.append(1) or real(self, e)
    )
    intervened = []
    for step, u_ref in enumerate(u_refs):
        past = [*online.controls, u_ref][-min(step + 1, window) :]
        u, info = online(step, u_ref)
        batch = {
            "embeddings": {
                "a": torch.stack([f["a"] for f in frames[step + 1 - len(past) : step + 1]])[None]
            },
            "controls": torch.tensor(np.array(past), dtype=torch.float32)[None],
        }
        h = plain.heads(batch)
        r = plain.filter(h.a, h.b, u_ref[None])
        assert np.array_equal(u, r.u[0]) and info["intervened"] == bool(r.intervened[0])
        assert np.array_equal(info["barrier"], h.barrier[:, 0], equal_nan=True)
        intervened.append(info["intervened"])
    groups = len(online.flt._heads.groups)
    assert groups >= 5 and len(set(intervened)) == 2  # some steps intervene, others do not
    # the plain heads encode every frame of each window; the online ones each frame once
    assert len(calls) == groups * (12 + sum(min(s + 1, window) for s in range(12)))
