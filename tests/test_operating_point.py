"""A learned filter's operating point set by rate: ``margin: rate:q``."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from lit_safety.aggregators import create_aggregator
from lit_safety.filter.filter_spec import check_margin, margin_rate
from lit_safety.filter.operating_point import (
    intervention_share,
    margin_for_rate,
)
from lit_safety.outputs import Outputs


def outputs(action: np.ndarray) -> Outputs:
    """DH members' outputs with action values ``action`` [N, S, T] (a = 0, so b is the value)."""
    v = torch.as_tensor(action, dtype=torch.float32)
    n, s, t = v.shape
    return Outputs(
        [str(i) for i in range(n)],
        torch.zeros(n, dtype=torch.bool),
        torch.full_like(v, float("nan")),
        torch.zeros(n, s, t, 2),
        v.clone(),
        v.clone(),
        torch.ones(s, t, dtype=torch.bool),
        torch.ones(s, t, dtype=torch.bool),
        torch.arange(s),
    )


def test_the_margin_of_a_rate_flags_that_share_of_frames():
    """Hand-computed: one member whose values are 0, 1, ..., 99. A frame is flagged where its
    value is below the margin, so 30 % of them (0..29) are flagged for margins in (29, 30]."""
    out = outputs(np.arange(100.0)[None, :, None])
    uniform = create_aggregator("uniform")
    assert intervention_share(uniform, out, 0.0) == 0.0
    assert intervention_share(uniform, out, 29.5) == pytest.approx(0.30)
    margin, share = margin_for_rate(uniform, out, 0.30)
    assert margin == pytest.approx(29.5) and share == pytest.approx(0.30)  # the middle of (29, 30]


def test_a_majority_is_calibrated_on_its_votes_not_its_members_mean():
    """Three members on four frames; a frame is flagged where two of three values fall below
    the margin. Values per frame: (0, 0, 9), (1, 5, 5), (2, 2, -9), (3, 8, 8). At margin 2.5
    frames 0 and 2 are flagged (two votes each), frame 1 has one vote; the means (3, 3.7, -1.7,
    6.3) would flag frame 2 alone. By hand, the share is 0 for margins <= 0, 1/4 in (0, 2]
    (frame 0), 1/2 in (2, 5] (frame 2 too), 3/4 in (5, 8], and 1 above 8."""
    v = np.array([[0, 1, 2, 3], [0, 5, 2, 8], [9, 5, -9, 8]], float)[:, :, None]
    out, majority = outputs(v), create_aggregator("majority")
    assert intervention_share(majority, out, 2.5) == 0.5
    assert intervention_share(create_aggregator("uniform"), out, 2.5) == 0.25
    margin, share = margin_for_rate(majority, out, 0.25)
    assert margin == pytest.approx(1.0) and share == 0.25  # the middle of (0, 2]
    margin, share = margin_for_rate(majority, out, 0.4)  # no margin gives 0.4: the next share up
    assert margin == pytest.approx(3.5) and share == 0.5  # the middle of (2, 5]
    # 0.99: every frame, for any margin in (8, 10], where 10 is the largest value + 1
    assert margin_for_rate(majority, out, 0.99) == (pytest.approx(9.0), 1.0)


def test_a_margin_is_a_number_or_a_rate_strictly_between_0_and_1():
    assert check_margin(-0.2) and check_margin(0) and check_margin("rate:0.1")
    assert margin_rate("rate:0.1") == 0.1 and margin_rate(-0.2) is None
    for bad in ("rate:0", "rate:1", "rate:1.5", "rate:x", "fast", True, None):
        assert not check_margin(bad), bad


def test_a_closed_loop_filter_at_the_calibrated_margin_intervenes_on_that_share(tmp_path, tracking):
    """End to end: a member trained on a dataset; ``margin: rate:0.25`` sets its margin from its
    own training split (read through its ``split`` tag), and the safety filter the closed loop
    drives, run on the same training windows at that margin, intervenes on the same share."""
    from lit_safety.backbones import create_backbone
    from lit_safety.data.datamodule import SafetyDataModule
    from lit_safety.data.embedding import embed
    from lit_safety.data.scenarios import read_scenarios
    from lit_safety.filter.filter_spec import FilterSpec
    from lit_safety.filter.operating_point import (
        filter_members,
        set_operating_points,
        training_outputs,
    )
    from lit_safety.filter.policy import SpecError
    from lit_safety.filter.safety_filter import SafetyFilter
    from lit_safety.members import client, load_member
    from lit_safety.train import TrainConfig, train_member
    from tests.fake_deepaccident import make_fake_with_gaps

    root = make_fake_with_gaps(tmp_path / "da", frames=20)
    embed(read_scenarios(root), create_backbone("random-vit"), progress=False, workers=0)
    r = train_member(
        TrainConfig(
            data=str(root),
            method="dh",
            backbone="random-vit",
            max_epochs=1,
            progress=False,
            out=str(tmp_path / "m"),
        )
    )
    client().set_registered_model_alias("dh-random-vit", "op-1", r.version)
    f = FilterSpec(
        name="f",
        aggregation="majority",
        margin="rate:0.25",
        members=[{"model": "dh-random-vit", "pool": "op"}],
    )
    said = []
    set_operating_points([f], str(root), log=lambda *a, **k: said.append(a[0]))
    c = f.calibration
    assert isinstance(f.margin, float) and c.rate == 0.25 and c.frames > 0
    assert 0.25 <= c.share < 0.25 + 2 / c.frames and "training frames (rate:0.25)" in said[0]

    dm = SafetyDataModule(str(root), backbones=["random-vit"], batch_size=512)
    dm.setup()
    box = ([-10.0, -10.0], [10.0, 10.0])  # the fake controls (vx, town) lie outside highway's box
    flt = SafetyFilter(
        [load_member("dh-random-vit", version=r.version)[0]], box, "majority", margin=f.margin
    )
    flagged = []
    for batch in dm.loader("train"):
        heads = flt.heads(batch)
        flagged.append(flt.filter(heads.a, heads.b, batch["controls"][:, -1].numpy()).intervened)
    assert np.concatenate(flagged).mean() == pytest.approx(c.share)

    refs, models = filter_members(replace(f, margin="rate:0.25"))
    elsewhere = [replace(refs[0], split_hash="0123456789abcdef")]  # trained on another split
    with pytest.raises(SpecError, match="another dataset or split"):
        training_outputs(f, str(root), elsewhere, models)
