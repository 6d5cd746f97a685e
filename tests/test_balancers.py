"""The balancers beyond fixed and Kendall: their arithmetic on hand-computed cases, against the
reference implementations (torchjd's mtl_backward, FAMO's own code), their state through a
state_dict, and the gradient-aggregating training step on a real network."""

import math

import pytest
import torch

from mtlfw.balancers import DWA, FAMO, Balanced, GradientBalancer, GradNorm
from mtlfw.registry import BALANCERS
from mtlfw.registry.builtins import register_builtin

register_builtin()
NEW = ["balanced", "dwa", "famo", "gradnorm", "pcgrad", "cagrad", "imtl", "nash_mtl", "aligned_mtl", "upgrad", "mgda"]


def test_every_balancer_is_registered_and_builds_from_its_config():
    from hydra import compose, initialize_config_module
    from omegaconf import OmegaConf

    assert set(NEW) | {"fixed", "kendall"} <= set(BALANCERS.names())
    with initialize_config_module("mtlfw.conf", version_base="1.3"):
        for name in NEW:
            cfg = compose("train", overrides=["+task=all", f"balancer={name}"])
            bal = BALANCERS.build(OmegaConf.to_container(cfg.balancer, resolve=True), tasks=list(cfg.heads))
            assert bal.kind == ("gradient" if name not in ("balanced", "dwa", "famo") else "loss"), name
            assert bal.weights()["ip"] > 0  # the task config's prior reaches every balancer
    with pytest.raises(ValueError, match="upgrad balancer: level must be one of \\('features', 'parameters'\\)"):
        BALANCERS.build({"name": "upgrad", "level": "voxels"}, tasks=["fg"])


def _l(*vals):
    return {t: torch.tensor(v) for t, v in zip("ab", vals, strict=False)}


def test_balanced_weights_are_one_over_the_mean_warmup_loss_and_then_fixed():
    bal = Balanced(["a", "b"], warmup=2).train()
    with torch.enable_grad():
        assert bal.combine(_l(2.0, 10.0)).item() == pytest.approx(2.0)  # 2/2 + 10/10
        bal.combine(_l(4.0, 30.0))
        assert bal.weights() == pytest.approx({"a": 1 / 3, "b": 1 / 20})
        total = bal.combine(_l(1.0, 1.0))
    assert total.item() == pytest.approx(1 / 3 + 1 / 20)
    assert bal.initial_losses() == pytest.approx({"a": 3.0, "b": 20.0})


def test_dwa_weights_follow_the_epoch_loss_ratios():
    bal = DWA(["a", "b"], temperature=2.0).train()
    with torch.enable_grad():
        for epoch, steps in enumerate([[(1.0, 4.0), (3.0, 4.0)], [(1.0, 3.0)]]):
            bal.new_epoch(epoch)
            for a, b in steps:
                bal.combine(_l(a, b))
                assert bal.weights() == {"a": 1.0, "b": 1.0}  # the first two epochs: weight 1
        bal.new_epoch(2)
        bal.new_epoch(2)  # a resumed run calls it again for the same epoch: nothing moves
        ra, rb = 1.0 / 2.0, 3.0 / 4.0  # epoch means: a 2 -> 1, b 4 -> 3
        ea, eb = math.exp(ra / 2), math.exp(rb / 2)
        bal.combine(_l(1.0, 1.0))
    assert bal.weights() == pytest.approx({"a": 2 * ea / (ea + eb), "b": 2 * eb / (ea + eb)})


def test_famo_follows_its_reference_implementation():
    """The reference FAMO code (github.com/Cranial-XIX/FAMO, ``FAMO.get_weighted_loss`` and
    ``update``), with the next step's losses as the losses after the update."""
    seq = [(2.0, 0.5), (1.5, 0.45), (1.2, 0.44), (0.9, 0.43), (0.8, 0.30), (0.7, 0.29)]
    w = torch.zeros(2, requires_grad=True)
    opt = torch.optim.Adam([w], lr=0.025, weight_decay=0.001)
    ref_grads, ref_logits = [], []
    for i, ls in enumerate(seq):
        losses = torch.tensor(ls, requires_grad=True)
        z = torch.softmax(w, -1)
        d = losses + 1e-8
        c = (z / d).sum().detach()
        (d.log() * z / c).sum().backward(inputs=[losses])
        ref_grads.append(losses.grad.clone())
        if i + 1 < len(seq):
            delta = (torch.tensor(ls) + 1e-8).log() - (torch.tensor(seq[i + 1]) + 1e-8).log()
            with torch.enable_grad():
                g = torch.autograd.grad(torch.softmax(w, -1), w, grad_outputs=delta)[0]
            opt.zero_grad()
            w.grad = g
            opt.step()
            ref_logits.append(w.detach().clone())
    bal = FAMO(["a", "b"]).train()
    for i, ls in enumerate(seq):
        losses = {t: torch.tensor(v, requires_grad=True) for t, v in zip("ab", ls, strict=True)}
        with torch.enable_grad():
            bal.combine(losses).backward()
        got = torch.tensor([losses["a"].grad.item(), losses["b"].grad.item()])
        assert torch.allclose(got, ref_grads[i], rtol=1e-5), (i, got, ref_grads[i])
        assert list(bal.weights().values()) == pytest.approx(got.tolist(), rel=1e-5)  # the logged weights
        if i >= 1:
            assert torch.allclose(bal.logits.float(), ref_logits[i - 1], atol=1e-6)
    assert bal.logits[0] < bal.logits[1]  # task a's log-loss fell faster (2 -> 0.7 against 0.5 -> 0.29): less weight


def test_gradnorm_moves_weights_towards_equal_scaled_gradient_norms():
    bal = GradNorm(["a", "b"], alpha=1.5, lr=0.025).train()
    gram = torch.tensor([[4.0, 0.0], [0.0, 1.0]], dtype=torch.float64)  # gradient norms 2 and 1
    with torch.enable_grad():
        w0 = bal.task_weights(gram, _l(1.0, 1.0))
        w1 = bal.task_weights(gram, _l(1.0, 1.0))
    assert w0.tolist() == [1.0, 1.0]
    # G = (2, 1), target mean(G) * 1 = 1.5: d/da = sign(G - target) * norm = (+2, -1); Adam's first
    # step moves each by lr; the sum stays 2
    assert w1.tolist() == pytest.approx([0.975, 1.025], abs=1e-6)
    for _ in range(300):
        with torch.enable_grad():
            w = bal.task_weights(gram, _l(1.0, 1.0))
    assert (w[0] * 2).item() == pytest.approx((w[1] * 1).item(), rel=0.05)  # equal weighted norms at the end


def _training(bal):
    return bal.train()


@pytest.mark.parametrize("name", ["nash_mtl", "pcgrad", "gradnorm", "upgrad"])
def test_gradient_balancer_state_resumes_from_its_state_dict(name):
    torch.manual_seed(0)
    grams = []
    for _ in range(6):
        j = torch.randn(3, 40, dtype=torch.float64)
        j[1] -= 1.5 * j[0]  # some conflict
        grams.append(j @ j.T)
    losses = {t: torch.tensor(1.0 + 0.1 * i) for i, t in enumerate("abc")}
    ref = BALANCERS.build({"name": name}, tasks=list("abc")).train()
    with torch.enable_grad():
        out_ref = [ref.task_weights(g, losses) for g in grams]
        first = BALANCERS.build({"name": name}, tasks=list("abc")).train()
        for g in grams[:3]:
            first.task_weights(g, losses)
        state = {k: v.clone() for k, v in first.state_dict().items()}
        second = BALANCERS.build({"name": name}, tasks=list("abc")).train()
        second.load_state_dict(state)
        out = [second.task_weights(g, losses) for g in grams[3:]]
    for a, b in zip(out_ref[3:], out, strict=True):
        assert torch.equal(a, b), (name, a, b)


def test_nash_mtl_weights_are_the_bargaining_solution():
    torch.manual_seed(1)
    j = torch.randn(3, 50, dtype=torch.float64)
    g = j @ j.T
    bal = BALANCERS.build({"name": "nash_mtl", "max_norm": 0.0}, tasks=list("abc")).train()
    with torch.enable_grad():
        for _ in range(3):  # warm-started solves converge
            a = bal.task_weights(g, {t: torch.tensor(1.0) for t in "abc"})
    # the Nash bargaining solution: alpha_i (G alpha)_i = 1 for every task
    assert (a * (g @ a)).tolist() == pytest.approx([1.0, 1.0, 1.0], rel=0.05)


# --- the gradient-aggregating step on a real network ---


@pytest.fixture(scope="module")
def model_and_batch(cache_dir):
    from hydra import compose, initialize_config_module
    from omegaconf import OmegaConf

    from mtlfw.model import MultiTaskModel
    from mtlfw.train import build_datamodule

    with initialize_config_module("mtlfw.conf", version_base="1.3"):
        cfg = compose("train", overrides=["+task=all", "data.train_frames=1", "data.val_frames=1", "data.beams=32",
                                          "data.batch_size=1", f"data.cache_dir={cache_dir}"])
    dm = build_datamodule(cfg)
    dm.setup("validate")
    batch = next(iter(dm.val_dataloader()))
    torch.manual_seed(0)
    model = MultiTaskModel(OmegaConf.to_container(cfg.model.backbone, resolve=True), OmegaConf.to_container(cfg.heads, resolve=True))
    return model.train(), batch, dict(cfg.balancer.weights)


class _Ones(GradientBalancer):
    def weigh(self, gramian, present, losses):
        return torch.ones(len(present), dtype=torch.float64)


def _grads(model):
    return {n: (p.grad.clone() if p.grad is not None else torch.zeros_like(p)) for n, p in model.named_parameters()}


def _step(model, batch, bal):
    from mtlfw.balancers.gradient import aggregate, task_losses

    model.zero_grad(set_to_none=True)
    _, losses, ctx = task_losses(model, batch, bal.level)
    aggregate(model, bal, losses, ctx).backward()
    return losses


@pytest.mark.parametrize("level", ["features", "parameters"])
def test_aggregated_step_with_unit_weights_is_the_weighted_sum_gradient(model_and_batch, level):
    model, batch, weights = model_and_batch
    tasks = list(model.heads)
    prior = {t: float(weights.get(t, 1.0)) for t in tasks}
    model.zero_grad(set_to_none=True)
    losses = model.losses(model(batch), batch)
    sum(prior[t] * v for t, v in losses.items()).backward()
    ref = _grads(model)
    got_losses = _step(model, batch, _Ones(tasks, prior, level=level).train())
    assert {t: float(v.detach()) for t, v in got_losses.items()} == pytest.approx({t: float(v.detach()) for t, v in losses.items()}, rel=1e-6)
    got = _grads(model)
    for n, g in ref.items():
        scale = float(g.abs().max()) + 1e-12
        assert float((got[n] - g).abs().max()) <= 1e-4 * scale, n


def test_parameter_level_upgrad_equals_torchjd_mtl_backward(model_and_batch):
    from torchjd.aggregation import UPGrad
    from torchjd.autojac import jac_to_grad, mtl_backward

    model, batch, weights = model_and_batch
    tasks = list(model.heads)
    prior = {t: float(weights.get(t, 1.0)) for t in tasks}
    shared = [p for p in model.backbone.parameters() if p.requires_grad]
    # torchjd: the Jacobian of the losses with respect to the backbone through its features, UPGrad
    model.zero_grad(set_to_none=True)
    feats = model.backbone(batch)
    losses = model.losses(model.heads_forward(feats), batch)
    order = [t for t in tasks if t in losses]
    mtl_backward([prior[t] * losses[t] for t in order], features=[feats.voxel.features, feats.bev],
                 tasks_params=[list(model.heads[t].parameters()) for t in order], shared_params=shared,
                 parallel_chunk_size=1)
    jac_to_grad(shared, UPGrad())
    ref = _grads(model)
    _step(model, batch, BALANCERS.build({"name": "upgrad", "level": "parameters", "weights": prior}, tasks=tasks).train())
    got = _grads(model)
    for n, g in ref.items():
        scale = float(g.abs().max()) + 1e-12
        assert float((got[n] - g).abs().max()) <= 2e-4 * scale, n


def test_feature_level_upgrad_removes_conflict_on_the_features(model_and_batch):
    """At the feature level the aggregated feature gradient is torchjd's UPGrad of the tasks'
    feature gradients: no task's loss rises to first order through the features."""
    from torchjd.aggregation import UPGrad

    from mtlfw.balancers.gradient import task_losses

    model, batch, weights = model_and_batch
    tasks = list(model.heads)
    prior = {t: float(weights.get(t, 1.0)) for t in tasks}
    bal = BALANCERS.build({"name": "upgrad", "weights": prior}, tasks=tasks).train()
    _, losses, ctx = task_losses(model, batch, "features")
    rows = []
    for t in [t for t in tasks if t in losses]:
        gs = torch.autograd.grad(prior[t] * losses[t], ctx["leaves"], retain_graph=True, allow_unused=True)
        rows.append(torch.cat([(torch.zeros_like(x) if g is None else g).flatten() for g, x in zip(gs, ctx["leaves"], strict=True)]))
    jac = torch.stack(rows)
    w = bal.task_weights(jac @ jac.T, losses).float()
    assert torch.allclose(w @ jac, UPGrad()(jac), rtol=1e-4, atol=1e-7 * float(jac.abs().max()))
    assert bool(((jac @ (w @ jac)) >= -1e-6 * float((jac @ jac.T).abs().max())).all())  # every task's loss decreases


def test_a_balancer_that_is_not_a_balancer_subclass_is_refused_by_the_training_module():
    from mtlfw.lit import MultiTaskLitModule

    class Loose:
        def __init__(self, tasks):
            self.tasks = tasks

        def combine(self, losses):
            return sum(losses.values())

    BALANCERS.register("test_loose_balancer")(Loose)
    with pytest.raises(TypeError, match="balancer 'test_loose_balancer' built a .*Loose; a balancer must be a subclass of "
                                        "mtlfw.balancers.Balancer"):
        MultiTaskLitModule({"backbone": {"name": "unet3d"}, "heads": {"fg": {"name": "fg"}}},
                           {"name": "test_loose_balancer"}, {"name": "adam"})
