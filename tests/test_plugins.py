"""The three worked plugin examples of the README, each by hand (their learning is tested with
every other registered method in ``test_methods``)."""

import numpy as np
import torch
from PIL import Image

from lit_safety.aggregators import aggregator_names, create_aggregator
from lit_safety.backbones import backbone_names, create_backbone
from lit_safety.filter.safety_filter import SafetyFilter
from lit_safety.methods import create_method, method_names
from tests.conftest import BOUNDS, DIMS, outputs


def test_plugins_are_discovered_without_an_import_list():
    assert "dh-logistic" in method_names()
    assert "pixels" in backbone_names()
    assert "unanimous" in aggregator_names()


def test_unanimity_decides_by_veto():
    out = outputs([[[1.0], [1.0], [-1.0]], [[1.0], [-1.0], [-1.0]]])  # 2 members, 3 segments
    assert create_aggregator("unanimous").decide(out).action.flatten().tolist() == [
        True,
        False,
        False,
    ]


def test_unanimity_filters_with_every_members_row():
    a = np.zeros((2, 1, 2))
    a[0, 0], a[1, 0] = [-1.0, 0.0], [0.0, -1.0]  # member 0: u0 <= 1; member 1: u1 <= 0.2
    b = np.array([[1.0], [0.2]])
    f = SafetyFilter([None, None], BOUNDS, "unanimous", metric="euclidean")
    r = f.filter(a, b, np.array([[2.0, 0.1]]))  # only member 0 rejects u_ref
    assert r.constraints[0].tolist() == [0, 1]
    np.testing.assert_allclose(r.u, [[1.0, 0.1]], atol=1e-9)  # and member 1's row still holds
    assert not f.filter(a, b, np.array([[0.5, 0.1]])).intervened[0]


def test_pixels_backbone_is_the_shrunk_image():
    bb = create_backbone("pixels")
    img = Image.new("RGB", (32, 32), (255, 0, 51))
    x = bb.preprocess(img)
    assert x.shape == (3, 8, 8)
    emb = bb(x[None])
    assert emb.shape == (1, bb.embed_dim) == (1, 192) and bb.name == "pixels"
    expected = torch.tensor([1.0, -1.0, 51 / 255 / 0.5 - 1]).repeat_interleave(64)
    torch.testing.assert_close(emb[0], expected)


def test_logistic_dh_loss_by_hand():
    model = create_method("dh-logistic", **DIMS, eps=0.5)
    model.constraints = lambda x: (torch.zeros(*x.shape[:-1], 1, 2), x[..., :1])  # v = x0
    x = torch.tensor([[[1.0], [-1.0], [0.0]]]).expand(1, 3, 16)
    batch = {"controls": torch.zeros(1, 3, 2), "action_safe": torch.tensor([[True, False, True]])}
    loss = model.losses(batch, x)["loss"]
    # safe frame 0 (v = 1): softplus(-2); unsafe frame 1 (v = -1): softplus(-2)
    expected = 2 * torch.nn.functional.softplus(torch.tensor(-2.0))
    torch.testing.assert_close(loss, expected)


def test_an_aggregator_plugin_drives_the_closed_loop_with_no_other_edit(tmp_path, monkeypatch):
    """A closed-loop spec names the plugin ``unanimous`` as any other aggregation: the spec is
    accepted, and its filter's QP takes the plugin's rows (each member's, where one vetoes)."""
    from types import SimpleNamespace

    import yaml

    import lit_safety.filter.policies as policies
    from lit_safety.aggregators.unanimity import Unanimity
    from lit_safety.filter.closed_loop import load_spec

    path = tmp_path / "cl.yaml"
    members = [{"model": "idbf-x", "pool": "p"}]
    filters = [{"name": "veto", "aggregation": "unanimous", "members": members}]
    path.write_text(yaml.safe_dump({"name": "t", "data": str(tmp_path), "filters": filters}))
    spec = load_spec(str(path))
    assert [f.name for f in spec.filters] == ["none", "veto"]
    refs = [SimpleNamespace(key="idbf-x:1"), SimpleNamespace(key="idbf-x:2")]
    monkeypatch.setattr(policies, "filter_members", lambda f: (refs, [None, None]))
    monkeypatch.setattr(policies, "OnlineEmbedder", lambda models, data: None)
    flt = policies.build_policies(spec, spec.filters, {})["veto"].online.flt
    assert isinstance(flt.aggregator, Unanimity) and flt.keys == ["idbf-x:1", "idbf-x:2"]
    a = np.zeros((2, 1, 2))
    a[0, 0], a[1, 0] = [-1.0, 0.0], [0.0, -1.0]  # member 0: u0 <= 1; member 1: u1 <= 0.2
    b = np.array([[1.0], [0.2]])
    assert flt.filter(a, b, np.array([[2.0, 0.1]])).constraints[0].tolist() == [0, 1]
