import pickle

import numpy as np
import pytest
import torch

from lit_safety.data.labels import COLLISION, NORMAL, PRE_COLLISION
from lit_safety.data.synthetic import SyntheticDataModule
from lit_safety.members import RegistryUnavailable, client, load_member, load_member_dir
from lit_safety.methods import create_method, method_class, method_names
from lit_safety.methods.base import hinge
from lit_safety.methods.encoder import StateEncoder
from lit_safety.methods.sablas import straight_through
from lit_safety.train import TrainConfig, train_member
from tests.conftest import DIMS


class Lambda(torch.nn.Module):
    def __init__(self, fn):
        super().__init__()
        self.fn = fn

    def forward(self, x):
        return self.fn(x)


def batch_of(labels, controls):
    label = torch.tensor(labels)
    t = controls.shape[1]
    return {
        "label": label,
        "controls": controls,
        "state_safe": (label != COLLISION)[:, None].expand(-1, t),
        "action_safe": (label == NORMAL)[:, None].expand(-1, t),
    }


def with_toy_cbf(model):
    """B(x) = x0, f = (1, 0), g = I: so a = (1, 0) and b = 1 + αx0, by hand."""
    model.barrier = lambda x: x[..., 0]
    model.dynamics = lambda x: (
        torch.tensor([1.0, 0.0]).expand_as(x),
        torch.eye(2).expand(*x.shape, 2),
    )
    return model


def test_hinge_by_hand():
    v = torch.tensor([0.5, -0.2, 0.05, -0.3])
    safe = torch.tensor([True, True, False, False])
    # safe: (0 + 0.3) / 2 = 0.15; unsafe: (0.15 + 0) / 2 = 0.075, weighted x2
    assert hinge(v, safe, 0.1, 1.0, 2.0).item() == pytest.approx(0.3)
    # the unscored (not control-matched) samples 1 and 3 drop out: safe 0 / 1, unsafe 0.15 / 1
    scored = torch.tensor([True, False, True, False])
    assert hinge(v, safe, 0.1, 1.0, 2.0, scored).item() == pytest.approx(0.3)
    scored = torch.tensor([False, True, True, False])
    assert hinge(v, safe, 0.1, 1.0, 2.0, scored).item() == pytest.approx(0.3 + 0.3)


def test_idbf_loss_by_hand():
    model = with_toy_cbf(create_method("idbf", **DIMS, latent=2, alpha=0.5, dt=0.1))
    x = torch.tensor([[[0.5, 0.0], [0.2, 0.0]]])
    batch = batch_of([PRE_COLLISION], torch.tensor([[[2.0, 0.0], [0.0, 0.0]]]))
    terms = model.losses(batch, x)
    # x_pred = (0.5, 0) + 0.1·((1, 0) + (2, 0)) = (0.8, 0): mse = 0.6² / 2
    assert terms["dynamics"].item() == pytest.approx(0.18)
    assert terms["state"].item() == pytest.approx(0.0)  # B = 0.5, 0.2 >= eps on safe states
    # unsafe action: a·u + b = 2 + 1 + 0.5·0.5 = 3.25 -> ReLU(0.1 + 3.25)
    assert terms["derivative"].item() == pytest.approx(3.35)
    assert terms["loss"].item() == pytest.approx(0.18 + 3.35)


def test_sablas_loss_by_hand():
    model = with_toy_cbf(create_method("sablas", **DIMS, latent=2, alpha=0.5, dt=0.1))
    x = torch.tensor([[[0.5, 0.0], [0.2, 0.0]]])
    batch = batch_of([NORMAL], torch.tensor([[[2.0, 0.0], [0.0, 0.0]]]))
    terms = model.losses(batch, x)
    # x̂' takes the true next state: (B(x1) - B(x0)) / dt + αB(x0) = -3 + 0.25; safe action
    assert terms["derivative"].item() == pytest.approx(0.1 + 2.75)
    assert terms["loss"].item() == pytest.approx(0.18 + 2.85)


def test_dh_loss_by_hand():
    model = create_method("dh", **DIMS, latent=2, gamma_pos=1.0, gamma_neg=5.0)
    model.hyperplane = Lambda(lambda x: torch.cat([x, torch.full_like(x[..., :1], 0.5)], -1))
    x = torch.tensor([[[1.0, -1.0], [0.0, 0.0]], [[1.0, -1.0], [0.0, 0.0]]])
    u = torch.tensor([[[-1.0, 0.5], [0.0, 0.0]], [[1.0, 0.0], [0.0, 0.0]]])
    terms = model.losses(batch_of([NORMAL, COLLISION], u), x)
    # safe: a·u + b = -1 - 0.5 + 0.5 = -1 -> 1.1; unsafe: 1 + 0.5 = 1.5 -> 5·1.6
    assert terms["loss"].item() == pytest.approx(1.1 + 8.0)


def derivative_grads(create_graph):
    torch.manual_seed(0)
    model = create_method("idbf", **DIMS, alpha=0.0, create_graph=create_graph)
    x = torch.randn(4, 3, 16)
    batch = batch_of([NORMAL, PRE_COLLISION, NORMAL, COLLISION], torch.randn(4, 3, 2))
    loss = hinge(model.derivative(x, batch), batch["action_safe"][:, :-1], 0.1)
    loss.backward()
    return torch.cat(
        [
            p.grad.flatten() if p.grad is not None else torch.zeros(p.numel())
            for p in model.barrier_net.parameters()
        ]
    )


def test_idbf_derivative_term_trains_the_barrier():
    with_graph, detached = derivative_grads(True), derivative_grads(False)
    assert with_graph.abs().sum() > 1e-4
    assert detached.abs().sum() == 0  # the authors' detached ∇B leaves B untouched (α = 0)


def test_straight_through_has_true_value_and_nominal_gradient():
    w = torch.tensor(3.0, requires_grad=True)
    out = straight_through(2 * w, torch.tensor(5.0))
    assert out.item() == 5.0
    out.backward()
    assert w.grad.item() == 2.0


@pytest.mark.parametrize("method", ["idbf", "sablas", "dh"])
def test_constraint_matches_the_action_rule(method):
    torch.manual_seed(1)
    model = create_method(method, **DIMS, control_scale=[2.0, 0.5])
    x, u = torch.randn(6, 16), torch.randn(6, 2)
    a, b = model.constraint(x)
    value = (a * u).sum(-1) + b
    if method == "dh":
        out = model.hyperplane(x)
        direct = (out[:, :2] * (u / torch.tensor([2.0, 0.5]))).sum(-1) + out[:, 2]
    else:  # ∇B·(f + g·u/scale) + αB, by autograd on the whole expression
        xr = x.clone().requires_grad_(True)
        (grad,) = torch.autograd.grad(model.barrier(xr).sum(), xr)
        f, g = model.dynamics(x)
        un = u / torch.tensor([2.0, 0.5])
        direct = (grad * (f + (g @ un[..., None]).squeeze(-1))).sum(
            -1
        ) + model.hparams.alpha * model.barrier(x)
    torch.testing.assert_close(value, direct.detach(), rtol=1e-4, atol=1e-5)


def test_large_heads_by_config():
    deeper = create_method("idbf", **DIMS, head="deeper")
    wider = create_method("sablas", **DIMS, head="wider")
    sizes = lambda net: [m.out_features for m in net if isinstance(m, torch.nn.Linear)]  # noqa: E731
    assert sizes(deeper.barrier_net) == [95] * 5 + [1]
    assert sizes(wider.barrier_net) == [220, 220, 1]
    assert sizes(create_method("dh", **DIMS).hyperplane) == [64, 64, 3]


@pytest.mark.parametrize("method", method_names())  # every registered method, plugins included
def test_each_method_learns_a_known_safe_set(method, tmp_path):
    dm = SyntheticDataModule(600, seed=0)
    r = train_member(
        TrainConfig(
            method=method,
            backbone="synthetic",
            max_epochs=30,
            progress=False,
            register=False,
            out=str(tmp_path),
        ),
        datamodule=dm,
    )
    m = r.metrics
    assert m["val/action_safe_acc"] > 0.8 and m["val/action_unsafe_acc"] > 0.8
    if method_class(method).has_barrier:
        assert m["val/state_safe_acc"] > 0.85 and m["val/state_unsafe_acc"] > 0.85
    else:
        assert not any("state" in k for k in m)  # not applicable, not zero


def test_a_polytope_learns_a_steering_band_that_one_hyperplane_cannot(tmp_path):
    """Near the obstacle, steering hard either way is unsafe and straight ahead is safe: safe
    iff |u1| small, which two rows express and one cannot (it rules out one side only).
    """

    def balanced(method: str) -> float:
        # window 2: the one scored action is frame 0's, whose state sees no past control
        dm = SyntheticDataModule(600, seed=0, steer=True, low=-0.2, window=2)
        cfg = TrainConfig(
            method=method,
            backbone="synthetic",
            max_epochs=30,
            progress=False,
            register=False,
            out=str(tmp_path / method),
        )
        return train_member(cfg, datamodule=dm).metrics["val/action_bal_acc"]

    # of the actions, 0.45 are far (safe), 0.23 straight in the band (safe), 0.23 steering hard
    # in the band (unsafe, half to each side) and 0.09 collisions (unsafe). One row either
    # catches one side (balanced (1 + 0.64) / 2 = 0.82) or calls the whole band unsafe
    # ((0.66 + 1) / 2 = 0.83); mixing them is no better. Two rows can be exact
    polytope, plane = balanced("dh-polytope"), balanced("dh")
    assert polytope > 0.92 and plane < 0.88, (polytope, plane)


def test_several_rows_value_and_binding_row_by_hand():
    from lit_safety.methods.base import binding_row, row_values

    # rows: u1 <= 0.3 (-u1 + 0.3 >= 0) and u1 >= -0.3 (u1 + 0.3 >= 0); u = (1, 0.5), (0, -0.1)
    a = torch.tensor([[[0.0, -1.0], [0.0, 1.0]]] * 2)
    b = torch.tensor([[0.3, 0.3]] * 2)
    u = torch.tensor([[1.0, 0.5], [0.0, -0.1]])
    torch.testing.assert_close(row_values(a, b, u), torch.tensor([[-0.2, 0.8], [0.4, 0.2]]))
    a_k, b_k, value = binding_row(a, b, u)
    torch.testing.assert_close(a_k, torch.tensor([[0.0, -1.0], [0.0, 1.0]]))
    torch.testing.assert_close(b_k, torch.tensor([0.3, 0.3]))
    torch.testing.assert_close(value, torch.tensor([-0.2, 0.2]))
    # a member's action value is the least row's, and predict_batch reports that row
    model = create_method("dh-polytope", **DIMS)
    assert model.hparams.rows == 2 and model.hyperplane[-1].out_features == 6
    with pytest.raises(ValueError, match="2 rows"):
        model.constraint(torch.zeros(1, 16))
    x = torch.randn(5, 16)
    ak, bk = model.constraints(x)
    u = torch.randn(5, 2)
    want = ((ak * u[:, None]).sum(-1) + bk).min(-1).values
    torch.testing.assert_close(model.action_value(x, u), want)


def test_same_seed_same_metrics(tmp_path):
    def run():
        cfg = TrainConfig(
            method="sablas",
            backbone="synthetic",
            max_epochs=3,
            seed=7,
            progress=False,
            register=False,
            out=str(tmp_path),
        )
        return train_member(cfg, datamodule=SyntheticDataModule(300, seed=1)).metrics

    assert run() == run()


def test_registry_round_trip_is_bit_identical_and_pickle_free(tracking, tmp_path, monkeypatch):
    dm = SyntheticDataModule(300, seed=2)
    cfg = TrainConfig(
        method="idbf",
        backbone="synthetic",
        max_epochs=2,
        seed=3,
        progress=False,
        out=str(tmp_path / "members"),
    )
    r = train_member(cfg, datamodule=dm)
    assert r.version == "1"
    mv = client().get_model_version("idbf-synthetic", "1")
    assert mv.tags["method"] == "idbf" and mv.tags["seed"] == "3"
    assert {"git_commit", "dataset_hash", "hparams", "val/action_bal_acc"} <= set(mv.tags)
    # what else its numbers depend on: torch, and the CPU kernels it ran (README: Determinism)
    assert mv.tags["torch_version"] == torch.__version__
    assert mv.tags["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert mv.tags["torch_threads"] == str(torch.get_num_threads())
    run = client().get_run(r.run_id)
    assert run.data.params["cpu_capability"] == mv.tags["cpu_capability"] and mv.tags["cpu_model"]
    client().set_registered_model_alias("idbf-synthetic", "pool-a", "1")

    def no_pickle(*a, **k):
        raise AssertionError("a member load unpickled something")

    monkeypatch.setattr(pickle, "loads", no_pickle)
    monkeypatch.setattr(pickle, "load", no_pickle)
    monkeypatch.setattr(pickle, "Unpickler", no_pickle)
    by_version, _ = load_member("idbf-synthetic", version=1)
    by_alias, mv2 = load_member("idbf-synthetic", alias="pool-a")
    assert type(by_version) is type(r.model) and str(mv2.version) == "1"
    batch = next(iter(dm.loader("test")))
    want = r.model.eval().predict_batch(batch)
    for loaded in (by_version, by_alias):
        got = loaded.predict_batch(batch)
        for k in want:
            assert torch.equal(got[k], want[k]), k


def test_unreachable_registry_keeps_the_member_on_disk(tmp_path, monkeypatch):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:9")
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "0")
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_TIMEOUT", "2")
    cfg = TrainConfig(
        method="dh", backbone="synthetic", max_epochs=1, progress=False, out=str(tmp_path)
    )
    with pytest.raises(RegistryUnavailable, match="saved at") as err:
        train_member(cfg, datamodule=SyntheticDataModule(200))
    folder = str(err.value).split("saved at ")[1].split(" (")[0]
    assert load_member_dir(folder).hparams.backbone == "synthetic"


def test_bad_configuration_is_named():
    with pytest.raises(KeyError, match="unknown method 'cbf'"):
        TrainConfig.from_dict({"method": "cbf"})
    with pytest.raises(KeyError, match="unknown key 'learning_rate'"):
        TrainConfig.from_dict({"method": "idbf", "learning_rate": 1e-3})
    with pytest.raises(KeyError, match=r"unknown hyper-parameter\(s\) \['gamma_neg'\]"):
        TrainConfig.from_dict({"method": "idbf", "hparams": {"gamma_neg": 3}})
    assert TrainConfig.from_dict({"method": "dh", "gamma_neg": 3, "seed": 4}).hparams == {
        "gamma_neg": 3
    }


def test_embedding_width_mismatch_is_named():
    model = create_method("dh", **DIMS)
    batch = {"embeddings": {"syn": torch.zeros(2, 5, 2, 6)}, "controls": torch.zeros(2, 5, 2)}
    with pytest.raises(ValueError, match=r"have \(2, 6\) .* built for \(2, 8\)"):
        model.encode(batch)


def test_feasibility_penalty_by_hand():
    # a·u + b >= 0 with a = (1, 0), b = -10 over the box u0 in [-5, 5]: the best control gives -5,
    # so the penalty on a safe state is ReLU(eps - (-5)) = 5.1, weighted by 2
    model = create_method(
        "dh", **DIMS, eps=0.1, feasibility_weight=2.0, control_bounds=[[-5.0, -1.0], [5.0, 1.0]]
    )
    a, b = torch.tensor([[1.0, 0.0], [1.0, 0.0]]), torch.tensor([-10.0, 0.0])
    # the second state is feasible (best value 5 >= eps): only the first one counts, mean over safe
    # states
    got = model.feasibility_penalty(a, b, torch.tensor([True, True]))
    assert float(got) == pytest.approx(2.0 * 5.1 / 2)
    assert (
        float(model.feasibility_penalty(a, b, torch.tensor([False, True]))) == 0.0
    )  # unsafe states are free
    off = create_method("dh", **DIMS, control_bounds=[[-5.0, -1.0], [5.0, 1.0]])
    assert float(off.feasibility_penalty(a, b, torch.tensor([True, True]))) == 0.0  # off by default


@pytest.mark.parametrize("method", ["idbf", "sablas"])
@pytest.mark.parametrize("feasibility", [0.0, 1.0])
def test_the_loss_evaluated_once_per_batch_equals_the_one_evaluated_term_by_term(
    method, feasibility
):
    """f, g and B are computed once per batch in ``losses``; each term must equal the term built
    from ``constraint`` / ``next_state`` afresh, value and gradient."""
    torch.manual_seed(0)
    model = create_method(
        method, **DIMS, feasibility_weight=feasibility, control_bounds=[[-1.0, -1.0], [1.0, 1.0]]
    )
    leaf = torch.randn(4, 3, 16, requires_grad=True)
    x = leaf * 1.0  # a non-leaf with a graph, as the encoder's output
    batch = batch_of([NORMAL, PRE_COLLISION, NORMAL, COLLISION], torch.randn(4, 3, 2))
    fast = model.losses(batch, x)
    slow = model.derivative(x, batch)  # no step: everything afresh
    deriv = hinge(
        slow,
        batch["action_safe"][:, :-1],
        model.hparams.eps_deriv,
        1.0,
        model.hparams.unsafe_weight,
    )
    torch.testing.assert_close(fast["derivative"], deriv, rtol=1e-6, atol=1e-7)
    (g_fast,) = torch.autograd.grad(fast["derivative"], leaf, retain_graph=True)
    (g_slow,) = torch.autograd.grad(deriv, leaf)
    torch.testing.assert_close(g_fast, g_slow, rtol=1e-5, atol=1e-7)
    if feasibility:
        a, b = model.constraint(x[:, :-1], create_graph=True)
        expected = model.feasibility_penalty(a, b, batch["state_safe"][:, :-1])
        torch.testing.assert_close(fast["feasibility"], expected, rtol=1e-6, atol=1e-7)


def test_camera_fusion_is_the_layer_over_the_embedding_and_its_one_hot_code():
    from lit_safety.methods.encoder import StateEncoder

    torch.manual_seed(0)
    enc = StateEncoder(embed_dim=8, num_cameras=3, control_dim=2, camera_hidden=5)
    emb = torch.randn(4, 2, 3, 8, requires_grad=True)
    h, w = enc.fuse(emb)
    # the paper's form, built by hand: [norm(h^i), onehot(i)] through the camera MLP
    code = torch.eye(3).expand(4, 2, 3, 3)
    r = enc.camera(torch.cat([enc.norm(emb), code], -1))
    w_ref = enc.score(r).squeeze(-1).softmax(-1)
    torch.testing.assert_close(w, w_ref)
    torch.testing.assert_close(h, (w_ref.unsqueeze(-1) * r).sum(-2))
    (g,) = torch.autograd.grad(h.sum(), emb)
    (g_ref,) = torch.autograd.grad((w_ref.unsqueeze(-1) * r).sum(-2).sum(), emb)
    torch.testing.assert_close(g, g_ref)


def test_concat_fusion_keeps_every_camera_unweighted():
    torch.manual_seed(0)
    enc = StateEncoder(embed_dim=8, num_cameras=3, control_dim=2, camera_hidden=5, fusion="concat")
    emb = torch.randn(4, 3, 8)
    h, w = enc.fuse(emb)
    assert h.shape == (4, 15) and w.shape == (4, 3)
    # camera 1's block is its own projection, whatever the other cameras show
    other = emb.clone()
    other[:, [0, 2]] = torch.randn(4, 2, 8)
    np.testing.assert_allclose(enc.fuse(other)[0][:, 5:10].detach(), h[:, 5:10].detach(), atol=1e-6)
    assert not torch.allclose(enc.fuse(other)[0][:, :5], h[:, :5])
    with pytest.raises(ValueError, match="fusion must be one of"):
        StateEncoder(embed_dim=8, num_cameras=3, control_dim=2, fusion="sum")


def test_standard_input_norm_is_invariant_to_each_dimensions_scale_and_shift():
    """Standardised per (camera, dimension) on the training frames: an embedding whose every
    dimension is scaled and shifted (positive scale) gives the same states once refitted."""
    torch.manual_seed(0)
    enc = StateEncoder(embed_dim=8, num_cameras=3, control_dim=2, input_norm="standard")
    train = torch.randn(200, 3, 8)
    enc.fit_input_stats(train)
    scale, shift = torch.rand(3, 8) * 10 + 0.1, torch.randn(3, 8) * 50
    h, _ = enc.fuse(train[:10])
    enc.fit_input_stats(train * scale + shift)
    h2, _ = enc.fuse(train[:10] * scale + shift)
    np.testing.assert_allclose(h2.detach(), h.detach(), rtol=1e-4, atol=1e-5)
    assert set(enc.state_dict()) >= {"input_mean", "input_rstd"}  # saved with the member
    layer = StateEncoder(embed_dim=8, num_cameras=3, control_dim=2)
    assert "input_mean" not in layer.state_dict()


def test_a_member_of_the_demo_recipe_reaches_the_linear_probe(tmp_path):
    """Synthetic windows whose answer lies in the embeddings (a distance along one direction)
    and, in a band, in the control: a DH member of the demo's recipe (``sweeps/demo.yaml``'s
    fixed settings and DH's own: concat, standard, state_hidden 128, the moving average)
    scores at least the linear probe of the same embeddings, less 3 points."""
    from pathlib import Path
    from types import SimpleNamespace

    from lit_safety.ensembles.baselines import baseline_outputs
    from lit_safety.outputs import labels, member_decisions, member_outputs
    from lit_safety.stats import balanced_accuracy
    from lit_safety.sweep.spec import load_spec

    # batches of 24: enough steps for the moving average (a horizon of 33 steps at 0.97) to
    # forget the first epochs, as it does in the demo's 400 (at 48, 5 steps an epoch, the
    # average still held the early weights and scored 0.69 against the probe's 0.94)
    dm = SyntheticDataModule(300, cameras=3, dim=16, seed=3, noise=1.0, batch_size=24)
    demo = load_spec(Path(__file__).parent.parent / "sweeps" / "demo.yaml")
    recipe = {**demo.fixed, **demo.fixed_by_method.get("dh", {})}
    assert {"fusion": "concat", "input_norm": "standard", "ema": 0.97}.items() <= recipe.items()
    cfg = TrainConfig(
        method="dh",
        backbone="synthetic",
        max_epochs=10,
        progress=False,
        register=False,
        out=str(tmp_path),
        hparams=recipe,
    )
    model = train_member(cfg, datamodule=dm).model.eval()
    out = member_outputs(model, dm.loader("test"), "m")
    safe = labels(out, "action").numpy()
    member = balanced_accuracy(member_decisions(out, "action")[0][0].numpy(), safe)
    dm.scenarios = SimpleNamespace(controls=lambda: dm.splits["train"].controls.numpy())
    probe_out = baseline_outputs(dm, ["test"], name="linear-probe:synthetic")["test"]
    probe = balanced_accuracy(member_decisions(probe_out, "action")[0][0].numpy(), safe)
    assert 0.6 < probe < 0.97, probe  # the noise leaves room either way
    assert member >= probe - 0.03, (member, probe)


def test_dropout_drops_fused_features_in_training_only():
    """``dropout`` zeroes fused camera features while training (the survivors scaled by
    1/(1-p)); in eval, the members' scoring and the filter's, the states are the plain ones."""
    torch.manual_seed(0)
    kwargs = dict(embed_dim=8, num_cameras=3, control_dim=2, camera_hidden=5, fusion="concat")
    plain, dropped = StateEncoder(**kwargs), StateEncoder(**kwargs, dropout=0.5)
    dropped.load_state_dict(plain.state_dict())
    emb, u = torch.randn(4, 2, 3, 8), torch.randn(4, 2, 2)
    dropped.eval()
    torch.testing.assert_close(dropped(emb, u), plain(emb, u), rtol=0, atol=0)
    dropped.train()
    torch.manual_seed(1)
    states = dropped(emb, u)
    assert not torch.allclose(states, plain(emb, u))
    # the same draw by hand: F.dropout's mask on h*, then the plain recurrence
    torch.manual_seed(1)
    h, _ = plain.fuse(emb)
    mask = torch.nn.functional.dropout(torch.ones_like(h), 0.5, True)
    assert set(mask.unique().tolist()) == {0.0, 2.0}
    x = torch.zeros(4, plain.latent)
    for t, prev in ((0, torch.zeros(4, 2)), (1, u[:, 0])):
        x = plain.state(torch.cat([(h * mask)[:, t], x, prev], -1))
    torch.testing.assert_close(states[:, -1], x)
    with pytest.raises(ValueError, match="dropout must be in"):
        StateEncoder(**kwargs, dropout=1.0)


def test_ema_validates_and_keeps_the_moving_average_of_the_weights():
    """``ema`` = d: after each step the average moves to w_avg + (1 - d)(w - w_avg), from the
    first step's weights; validation (and so ``KeepBest``) sees the average, training resumes
    on the trained weights."""
    model = create_method("dh", **DIMS, ema=0.75)
    params = list(model.parameters())
    first = [p.detach().clone() for p in params]
    model.on_train_batch_end(None, None, 0)  # the average starts at the first step's weights
    with torch.no_grad():
        for p in params:
            p.add_(1.0)
    model.on_train_batch_end(None, None, 1)
    trained = [p.detach().clone() for p in params]
    model.on_validation_epoch_start()
    for p, w0 in zip(params, first, strict=True):
        torch.testing.assert_close(p.detach(), w0 + 0.25)  # 0.75 w0 + 0.25 (w0 + 1)
    model.on_train_epoch_start()
    for p, w in zip(params, trained, strict=True):
        torch.testing.assert_close(p.detach(), w, rtol=0, atol=0)
    plain = create_method("dh", **DIMS)
    plain.on_train_batch_end(None, None, 0)
    assert getattr(plain, "_average", None) is None  # off by default: nothing kept
