import pytest
import torch

from lit_safety.aggregators import create_aggregator
from lit_safety.aggregators.averaging import softmax_adam
from lit_safety.metrics import accuracies, eir, relu_loss, zero_one_loss
from lit_safety.outputs import Outputs
from tests.conftest import outputs


def test_majority_tie_is_unsafe():
    out = outputs([[[1.0], [1.0], [-1.0]], [[-1.0], [1.0], [-1.0]]])  # 2 members, 3 segments
    d = create_aggregator("majority").decide(out)
    assert d.action.flatten().tolist() == [False, True, False]  # 1-1 tie -> unsafe; 2-0 -> safe


def test_dh_members_vote_on_actions_only():
    out = outputs(
        action=[[[1.0]], [[1.0]], [[-1.0]]],
        state=[[[-1.0]], [[float("nan")]], [[float("nan")]]],
        is_cbf=[True, False, False],
    )
    d = create_aggregator("majority").decide(out)
    assert d.action.item() is True  # 2 of 3 safe
    assert d.state.item() is False  # the one CBF member calls the state unsafe


def test_uniform_average_of_affine_constraints_is_the_averaged_constraint():
    torch.manual_seed(0)
    n, s, t = 4, 6, 3
    a, b, u = torch.randn(n, s, t, 2), torch.randn(n, s, t), torch.randn(s, t, 2)
    action = (a * u).sum(-1) + b
    out = Outputs(
        [f"m:{i}" for i in range(n)],
        torch.ones(n, dtype=torch.bool),
        torch.randn(n, s, t),
        a,
        b,
        action,
        torch.ones(s, t, dtype=torch.bool),
        torch.ones(s, t, dtype=torch.bool),
        torch.arange(s),
    )
    d = create_aggregator("uniform").decide(out)
    torch.testing.assert_close(d.action_value, (d.a * u).sum(-1) + d.b)
    torch.testing.assert_close(d.a, a.mean(0))
    torch.testing.assert_close(d.state_value, out.state.mean(0))


def test_learned_weights_stay_on_the_simplex_and_favour_the_right_member():
    # member 0 is right on every sample, member 1 is always wrong, member 2 is noise
    safe = torch.tensor([[True, True], [False, False]] * 20)
    sign = torch.where(safe, 1.0, -1.0)
    good, bad = sign, -sign
    noise = torch.randn_like(sign, generator=torch.Generator().manual_seed(0))
    out = outputs(torch.stack([good, bad, noise]), safe=safe)
    agg = create_aggregator("weighted", steps=200)
    agg.fit(out)
    w = agg.learned
    assert torch.all(w >= 0) and w.sum().item() == pytest.approx(1.0, abs=1e-6)
    assert w.argmax() == 0 and w[0] > 0.5 and w[1] < 0.15


def autograd_fit(values, safe, scored, steps=300, lr=0.05):
    """The weighted fit as autograd and torch.optim.Adam do it: the reference for fit_all."""
    lam = max(1.0, float(safe.sum() / (scored - safe).sum().clamp_min(1)))
    scale = values.abs().mean().clamp_min(1e-6)
    logits = torch.zeros(len(values), dtype=values.dtype, requires_grad=True)
    opt = torch.optim.Adam([logits], lr=lr)
    for _ in range(steps):
        v = (logits.softmax(0) @ values) / scale
        loss = ((torch.relu(-v) * safe + lam * torch.relu(v) * (1 - safe)) * scored).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return logits.detach().softmax(0)


def test_pools_fitted_together_get_each_pools_own_weights():
    g = torch.Generator().manual_seed(3)
    safe = torch.rand(400, 3, generator=g) > 0.3
    sign = torch.where(safe, 1.0, -1.0)
    bank = outputs(
        torch.stack([sign * k + 2.0 * torch.randn(400, 3, generator=g) for k in (1, 0.5, 0, -1)]),
        safe=safe,
    )
    pools = [[0, 1, 2, 3], [1, 3], [0, 2], [2]]
    singles, together = [], []
    for idx in pools:
        agg = create_aggregator("weighted")
        agg.fit(bank.select(idx))
        singles.append(agg)
    together = [create_aggregator("weighted") for _ in pools]
    type(together[0]).fit_all(together, [bank.select(idx) for idx in pools])
    flat = safe[:, :-1].flatten().double()
    for idx, one, batched in zip(pools, singles, together, strict=True):
        values = bank.action[idx][..., :-1].flatten(1).double()
        expected = autograd_fit(values, flat, torch.ones_like(flat))
        # the written-out gradient is autograd's: equal to rounding in float64
        lam = torch.tensor([max(1.0, float(flat.sum() / (1 - flat).sum()))], dtype=torch.float64)
        pool = torch.ones(1, len(idx), dtype=torch.bool)
        exact = softmax_adam(values, pool, flat, lam, values.abs().mean()[None], 300, 0.05)
        torch.testing.assert_close(exact[0], expected, atol=1e-10, rtol=0)
        # in float32 Adam's normalised steps amplify rounding, as they do for autograd's fit
        for agg in (one, batched):
            torch.testing.assert_close(agg.learned, expected.float(), atol=1e-3, rtol=0)
    assert singles[0].learned.argmax() == 0 and singles[0].learned[3] < 0.05  # the anti-member
    assert torch.equal(singles[3].learned, torch.ones(1))


def test_weighted_needs_the_validation_split_first():
    with pytest.raises(RuntimeError, match="fit"):
        create_aggregator("weighted").decide(outputs([[[1.0]]]))


def test_consensus_calls_m3_exactly_on_disagreement():
    # segments: agree safe, agree unsafe, disagree (M3 says safe), disagree (M3 says unsafe)
    m1 = [[1.0], [-1.0], [1.0], [-1.0]]
    m2 = [[1.0], [-1.0], [-1.0], [1.0]]
    m3 = [[-1.0], [1.0], [1.0], [-1.0]]
    out = outputs([m1, m2, m3, m3, m3])
    d = create_aggregator("consensus", m1="m:0", m2="m:1", m3=["m:2", "m:3", "m:4"]).decide(out)
    assert d.extra["m3_called"].flatten().tolist() == [False, False, True, True]
    assert d.action.flatten().tolist() == [True, False, True, False]


def test_eir_of_identical_members_is_zero():
    v = torch.tensor([[0.5, -0.2, 1.0, -1.0]])
    safe = torch.tensor([True, True, False, False])
    members = torch.cat([v, v, v])
    ens = create_aggregator("uniform").decide(outputs(members[:, :, None], safe=safe[:, None]))
    losses = relu_loss(members, safe)
    assert eir(losses, relu_loss(ens.action_value.flatten(), safe)) == pytest.approx(0.0)
    votes = members >= 0
    assert eir(zero_one_loss(votes, safe), zero_one_loss(votes[0], safe)) == pytest.approx(0.0)


def test_relu_loss_and_accuracies_by_hand():
    v = torch.tensor([0.5, -0.2, 0.1, -1.0])
    safe = torch.tensor([True, True, False, False])
    # (0 + 0.2 + 18·0.1 + 0) / 4
    assert relu_loss(v, safe).item() == pytest.approx(2.0 / 4)
    assert accuracies(v >= 0, safe) == (0.5, 0.5)


def test_averaging_beats_its_members_when_errors_are_independent():
    # three members each wrong on a different third of the samples: the vote is always right
    safe = torch.tensor([True, False] * 30)
    sign = torch.where(safe, 1.0, -1.0)
    members = sign.repeat(3, 1)
    for i in range(3):
        members[i, i * 20 : (i + 1) * 20] *= -1
    out = outputs(members[:, :, None], safe=safe[:, None])
    d = create_aggregator("majority").decide(out)
    assert accuracies(d.action.flatten(), safe) == (1.0, 1.0)
    assert eir(
        zero_one_loss(members >= 0, safe), zero_one_loss(d.action.flatten(), safe)
    ) == pytest.approx(1.0)


def test_table1_method_rows_come_from_the_spec(tmp_path):
    import yaml

    from lit_safety.ensembles.spec import SpecError, load_spec

    base = {"name": "t", "data": "d", "pool": "p", "methods": ["idbf", "dh"], "backbones": ["b"]}
    path = tmp_path / "spec.yaml"
    path.write_text(yaml.safe_dump(base))
    assert load_spec(path).combos() == [("idbf",), ("dh",)]  # the paper's rows that fit
    path.write_text(yaml.safe_dump({**base, "method_combos": [["dh", "idbf"]]}))
    assert load_spec(path).combos() == [("dh", "idbf")]
    path.write_text(yaml.safe_dump({**base, "method_combos": [["sablas"]]}))
    with pytest.raises(SpecError, match="method_combos"):
        load_spec(path)


def test_members_that_collapsed_to_one_answer_are_counted():
    import numpy as np

    from lit_safety.ensembles.build import member_row
    from lit_safety.ensembles.report import one_class_cell
    from lit_safety.ensembles.scoring import one_class
    from lit_safety.ensembles.spec import MemberRef

    assert one_class(np.array([1] * 99 + [0])) and one_class(np.array([0] * 100))
    assert not one_class(np.array([1] * 98 + [0] * 2))
    # 3 DH members on 100 segments of 2 frames (actions on the first): half of them unsafe.
    # m:0 calls every action safe, m:1 every action unsafe, m:2 is right on all of them
    safe = torch.tensor([[True, True]] * 50 + [[False, False]] * 50)
    sign = torch.where(safe, 1.0, -1.0)
    out = outputs(
        torch.stack([torch.ones(100, 2), -torch.ones(100, 2), sign]), is_cbf=[False] * 3, safe=safe
    )

    class OneSplit:
        bounds, resamples = None, {}

        def pick(self, split, refs):
            return out

    refs = [MemberRef(f"dh-x:{i}", str(i), "dh", "x", "member", "", "") for i in range(3)]
    row = member_row(refs, OneSplit(), "test")
    assert row["one_class"] == 2  # two collapsed, whatever their balanced accuracy (50 % each)
    assert row["action_bal"] == pytest.approx((0.5 + 0.5 + 1.0) / 3)
    assert row["action_one_class"] == 2 and "state_one_class" not in row  # DH: actions only
    assert "action_one_class_std" not in row  # counted, not averaged
    assert one_class_cell(row) == "2 of 3"
    cbf = {**row, "state_one_class": 1, "one_class": 3}
    assert one_class_cell(cbf) == "3 of 3 (actions 2, states 1)"
    assert one_class_cell({"members": 3}) == "-"  # an ensemble row


def test_one_class_counts_the_scored_frames_only():
    import numpy as np

    from lit_safety.ensembles.scoring import one_class

    # safe on the 90 unscored frames (-1), unsafe on all 10 scored ones: one answer where it counts
    labels = np.array([-1] * 90 + [1] * 5 + [0] * 5, dtype=np.int8)
    decisions = np.array([True] * 90 + [False] * 10)
    assert one_class(decisions, labels)
    assert not one_class(decisions)  # over every frame it looks mixed (90 % safe)


def test_the_vision_table_gives_the_mean_member_and_each_methods_best_on_val():
    from lit_safety.ensembles.claims import member_summary_rows
    from lit_safety.ensembles.scoring import Bank
    from lit_safety.ensembles.spec import MemberRef

    # 100 segments of 2 frames, half unsafe; actions scored on the first frame, states on both.
    # idbf:1 is right everywhere, idbf:2 calls all safe, dh:1 misses 20 of the 50 safe
    # segments (0.6 safe, 1.0 unsafe: 0.8), dh:2 calls all unsafe
    safe = torch.tensor([[True, True]] * 50 + [[False, False]] * 50)
    sign = torch.where(safe, 1.0, -1.0)
    dh1 = sign.clone()
    dh1[:20] = -1.0
    values = torch.stack([sign, torch.ones(100, 2), dh1, -torch.ones(100, 2)])
    out = outputs(values, state=values, is_cbf=[True, True, False, False], safe=safe)
    refs = [
        MemberRef(f"{m}-x", str(i), m, "x", "member", "", "")
        for m in ("idbf", "dh")
        for i in (1, 2)
    ]
    bank = Bank({"val": out, "test": out}, {r.key: i for i, r in enumerate(refs)})
    pools = {
        "idbf-x": refs[:2],
        "dh-x": refs[2:],
        "reference:idbf-objects": [MemberRef("ref", "1", "idbf", "objects", "member", "", "")],
    }
    mean, *best = member_summary_rows(bank, pools)
    assert mean["model"] == "mean of the 4 vision members"  # the reference pool is not vision
    assert mean["action_bal"] == pytest.approx((1.0 + 0.5 + 0.8 + 0.5) / 4)
    assert mean["state_bal"] == pytest.approx((1.0 + 0.5) / 2)  # CBF members only
    assert [(r["model"], r["member"]) for r in best] == [
        ("best idbf member (chosen on val)", "idbf-x:1"),
        ("best dh member (chosen on val)", "dh-x:1"),
    ]
    assert best[1]["action_bal"] == pytest.approx(0.8) and "state_bal" not in best[1]


def test_a_tables_rows_are_resampled_together_as_each_alone():
    """``drawn_decisions``: one product per kind for every row gives each row the counts its own
    resampling would; DH-only rows have no state counts, and a table of them alone is drawn."""
    import numpy as np

    from lit_safety.ensembles.scoring import drawn_decisions
    from lit_safety.stats import Resamples, drawn

    g = torch.Generator().manual_seed(3)
    safe = torch.rand(40, 3, generator=g) > 0.3
    values = torch.randn(3, 40, 3, generator=g) + torch.where(safe, 1.0, -1.0)
    cbf = outputs(values, state=values, safe=safe)
    dh = outputs(values, is_cbf=[False] * 3, safe=safe)
    r = Resamples.draw(np.arange(40) // 4, 200, seed=1)
    rows = [
        create_aggregator(name).decide(o) for name in ("majority", "uniform") for o in (cbf, dh)
    ]
    made = drawn_decisions(r, rows, cbf)
    for d, m in zip(rows, made, strict=True):
        alone = drawn(r, d.action[:, :-1].numpy(), safe[:, :-1].numpy())
        assert np.array_equal(m["action"].totals, alone.totals)
        assert ("state" in m) == (d.state is not None)
    assert set(made[0]) == {"action", "state"} and set(made[1]) == {"action"}
    dh_only = drawn_decisions(r, [rows[1], rows[3]], dh)
    assert [set(m) for m in dh_only] == [{"action"}, {"action"}]
