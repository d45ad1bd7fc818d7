"""flatwm.optim.SAM against a hand-written rule (base optimizers written out by hand too)."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from torch import Tensor, nn
from torch.func import functional_call

from flatwm.optim import SAM, perturbation

STEPS = 10


def make_model(seed: int = 0) -> nn.Module:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(4, 8), nn.Tanh(), nn.Linear(8, 3)).double()


def make_data(seed: int = 1) -> tuple[Tensor, Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(16, 4, generator=g, dtype=torch.float64), torch.randn(16, 3, generator=g, dtype=torch.float64)


def loss_of(model: nn.Module, params: dict[str, Tensor] | None, x: Tensor, y: Tensor) -> Tensor:
    out = model(x) if params is None else functional_call(model, params, (x,))
    return ((out - y) ** 2).mean()


# ---- the oracle: SAM and four base optimizers, written out on dicts of tensors -------------


def oracle_perturbation(
    w: dict[str, Tensor], g: dict[str, Tensor], rho: float, adaptive: bool, eta: float
) -> dict[str, Tensor]:
    t = {k: (w[k].abs() + eta) if adaptive else torch.ones_like(w[k]) for k in w}
    norm = math.sqrt(sum(float(((t[k] * g[k]) ** 2).sum()) for k in w))
    return {k: rho * t[k] ** 2 * g[k] / (norm + 1e-12) for k in w}


class OracleBase:
    """SGD (momentum, L2 weight decay), Adam (L2) and AdamW (decoupled), as their papers write them."""

    def __init__(self, kind: str, lr: float, **kw: float) -> None:
        self.kind, self.lr, self.kw, self.t = kind, lr, kw, 0
        self.m: dict[str, Tensor] = {}
        self.v: dict[str, Tensor] = {}

    def step(self, w: dict[str, Tensor], g: dict[str, Tensor]) -> dict[str, Tensor]:
        self.t += 1
        out = {}
        for k in w:
            wd = self.kw.get("weight_decay", 0.0)
            if self.kind == "sgd":
                d = g[k] + wd * w[k]
                mom = self.kw.get("momentum", 0.0)
                if mom:
                    self.m[k] = d if k not in self.m else mom * self.m[k] + d
                    d = self.m[k]
                out[k] = w[k] - self.lr * d
            else:
                b1, b2, eps = 0.9, 0.999, 1e-8
                grad = g[k] + wd * w[k] if self.kind == "adam" else g[k]
                base = w[k] * (1 - self.lr * wd) if self.kind == "adamw" else w[k]
                self.m[k] = b1 * self.m.get(k, torch.zeros_like(grad)) + (1 - b1) * grad
                self.v[k] = b2 * self.v.get(k, torch.zeros_like(grad)) + (1 - b2) * grad * grad
                mhat = self.m[k] / (1 - b1**self.t)
                vhat = self.v[k] / (1 - b2**self.t)
                out[k] = base - self.lr * mhat / (vhat.sqrt() + eps)
        return out


def oracle_run(
    kind: str, base_kw: dict, rho: float, adaptive: bool, eta: float, steps: int = STEPS
) -> dict[str, Tensor]:
    model = make_model()
    x, y = make_data()
    w = {k: v.detach().clone() for k, v in model.named_parameters()}
    opt = OracleBase(kind, **base_kw)

    def grad_at(p: dict[str, Tensor]) -> dict[str, Tensor]:
        p = {k: v.clone().requires_grad_(True) for k, v in p.items()}
        gs = torch.autograd.grad(loss_of(model, p, x, y), list(p.values()))
        return dict(zip(p, gs))

    for _ in range(steps):
        e = oracle_perturbation(w, grad_at(w), rho, adaptive, eta)
        g_sharp = grad_at({k: w[k] + e[k] for k in w})
        w = opt.step(w, g_sharp)
    return w


BASES = {
    "sgd": (torch.optim.SGD, dict(lr=0.1)),
    "sgd_momentum_wd": (torch.optim.SGD, dict(lr=0.05, momentum=0.9, weight_decay=1e-2)),
    "adam": (torch.optim.Adam, dict(lr=1e-2)),
    "adamw": (torch.optim.AdamW, dict(lr=1e-2, weight_decay=0.1)),
}
ORACLE_KIND = {"sgd": "sgd", "sgd_momentum_wd": "sgd", "adam": "adam", "adamw": "adamw"}


def run_sam(base: str, rho: float, adaptive: bool, eta: float, api: str, steps: int = STEPS, **sam_kw) -> nn.Module:
    model = make_model()
    x, y = make_data()
    cls, kw = BASES[base]
    opt = SAM(model.parameters(), cls, rho=rho, adaptive=adaptive, eta=eta, **sam_kw, **kw)
    for _ in range(steps):
        loss_of(model, None, x, y).backward()
        if api == "two_step":
            opt.first_step(zero_grad=True)
            loss_of(model, None, x, y).backward()
            opt.second_step(zero_grad=True)
        else:
            opt.step(lambda: loss_of(model, None, x, y).backward())
            opt.zero_grad()
    return model


@pytest.mark.parametrize("api", ["two_step", "closure"])
@pytest.mark.parametrize("adaptive,eta", [(False, 0.0), (True, 0.0), (True, 0.01)])
@pytest.mark.parametrize("base", list(BASES))
def test_matches_hand_written_rule(base: str, adaptive: bool, eta: float, api: str) -> None:
    rho = 0.05 if not adaptive else 0.5
    model = run_sam(base, rho, adaptive, eta, api)
    expected = oracle_run(ORACLE_KIND[base], BASES[base][1], rho, adaptive, eta)
    initial = dict(make_model().named_parameters())
    for k, p in model.named_parameters():
        assert (p - initial[k]).abs().max() > 1e-4, "the run must actually move the weights"
        assert (p.detach() - expected[k]).abs().max() <= 1e-12, k


@pytest.mark.parametrize("adaptive", [False, True])
@pytest.mark.parametrize("base", ["sgd", "adam"])
def test_matches_pytorch_optimizer_sam(base: str, adaptive: bool) -> None:
    pytorch_optimizer = pytest.importorskip("pytorch_optimizer")
    cls, kw = BASES[base]
    ours, theirs = make_model(), make_model()
    x, y = make_data()
    opt_a = SAM(ours.parameters(), cls, rho=0.1, adaptive=adaptive, **kw)
    opt_b = pytorch_optimizer.SAM(theirs.parameters(), cls, rho=0.1, adaptive=adaptive, **kw)
    for _ in range(STEPS):
        for model, opt in ((ours, opt_a), (theirs, opt_b)):
            loss_of(model, None, x, y).backward()
            opt.first_step(zero_grad=True)
            loss_of(model, None, x, y).backward()
            opt.second_step(zero_grad=True)
    for (k, a), b in zip(ours.named_parameters(), theirs.parameters()):
        assert (a - b).abs().max() <= 1e-7, k


@pytest.mark.parametrize("base", list(BASES))
def test_rho_zero_is_the_base_optimizer_exactly(base: str) -> None:
    cls, kw = BASES[base]
    sam_model, plain_model = make_model(), make_model()
    x, y = make_data()
    sam = SAM(sam_model.parameters(), cls, rho=0.0, **kw)
    plain = cls(plain_model.parameters(), **kw)
    for _ in range(STEPS):
        loss_of(sam_model, None, x, y).backward()
        sam.step(lambda: loss_of(sam_model, None, x, y).backward())
        sam.zero_grad()
        loss_of(plain_model, None, x, y).backward()
        plain.step()
        plain.zero_grad()
    for a, b in zip(sam_model.parameters(), plain_model.parameters()):
        assert torch.equal(a, b)


@pytest.mark.parametrize("adaptive", [False, True])
def test_perturbation_norm_and_exact_restore(adaptive: bool) -> None:
    model = make_model()
    x, y = make_data()
    groups = [
        {"params": list(model[0].parameters()), "lr": 0.1},
        {"params": list(model[2].parameters()), "lr": 0.01},
    ]
    opt = SAM(groups, torch.optim.SGD, rho=0.3, adaptive=adaptive)
    before = [p.detach().clone() for p in model.parameters()]
    loss_of(model, None, x, y).backward()
    opt.first_step()
    e = [p.detach() - w for p, w in zip(model.parameters(), before)]
    if adaptive:  # ||T^-1 e|| = rho with T = |w|
        scaled = [ei / w.abs() for ei, w in zip(e, before)]
    else:  # ||e|| = rho, over both parameter groups together
        scaled = e
    assert math.isclose(
        math.sqrt(sum(float((s**2).sum()) for s in scaled)), 0.3, rel_tol=1e-9
    )  # up to the 1e-12 in the denominator
    opt.second_step()
    # the base step starts from the restored w, bit for bit: SGD gives w - lr * grad L(w + e)
    for p, w, group_lr in zip(model.parameters(), before, [0.1, 0.1, 0.01, 0.01]):
        assert torch.equal(p.detach(), w.add(p.grad, alpha=-group_lr))
    opt2 = SAM(make_model().parameters(), torch.optim.SGD, rho=0.3, lr=0.0)
    m2_params = list(opt2.param_groups[0]["params"])
    saved = [p.detach().clone() for p in m2_params]
    for p in m2_params:
        p.grad = torch.randn_like(p)
    opt2.first_step()
    assert any(not torch.equal(p, w) for p, w in zip(m2_params, saved))
    opt2.second_step()  # lr = 0: the weights must be exactly the saved ones
    assert all(torch.equal(p, w) for p, w in zip(m2_params, saved))


def test_zero_gradient_gives_zero_perturbation_and_no_nan() -> None:
    for adaptive in (False, True):
        model = make_model()
        opt = SAM(model.parameters(), torch.optim.SGD, rho=0.1, adaptive=adaptive, lr=0.1)
        before = [p.detach().clone() for p in model.parameters()]
        for p in model.parameters():
            p.grad = torch.zeros_like(p)
        opt.first_step()
        assert all(torch.equal(p, w) for p, w in zip(model.parameters(), before))
        opt.second_step()
        assert all(torch.isfinite(p).all() for p in model.parameters())
    es = perturbation([torch.zeros(3, dtype=torch.float64)], [torch.zeros(3, dtype=torch.float64)], 0.1, adaptive=True)
    assert torch.equal(es[0], torch.zeros(3, dtype=torch.float64))


def test_parameters_without_gradient_are_skipped() -> None:
    model = make_model()
    x, y = make_data()
    frozen_w = model[0].weight.detach().clone()
    before = [p.detach().clone() for p in model.parameters()]
    opt = SAM(model.parameters(), torch.optim.SGD, rho=0.2, lr=0.1)
    loss_of(model, None, x, y).backward()
    model[0].weight.grad = None
    opt.first_step()
    assert torch.equal(model[0].weight, frozen_w)
    # the norm is over the parameters that have gradients only
    e_norm = math.sqrt(sum(float(((p.detach() - w) ** 2).sum()) for p, w in zip(model.parameters(), before)))
    assert math.isclose(e_norm, 0.2, rel_tol=1e-9)
    opt.second_step()
    assert torch.equal(model[0].weight, frozen_w)


def test_every_k_perturbs_only_every_kth_step() -> None:
    model = make_model()
    x, y = make_data()
    opt = SAM(model.parameters(), torch.optim.SGD, rho=0.1, every=3, lr=0.1)
    calls = []
    for i in range(7):
        assert opt.is_ascent_step == (i % 3 == 0)
        loss_of(model, None, x, y).backward()
        opt.step(lambda: calls.append(1) or loss_of(model, None, x, y).backward())
        opt.zero_grad()
    assert len(calls) == 3  # steps 0, 3 and 6
    # the plain steps are exactly the base optimizer's steps: replay with rho=0 on those steps
    ref = make_model()
    ref_opt = SAM(ref.parameters(), torch.optim.SGD, rho=0.1, lr=0.1)
    for i in range(7):
        ref_opt.rho = 0.1 if i % 3 == 0 else 0.0
        loss_of(ref, None, x, y).backward()
        ref_opt.step(lambda: loss_of(ref, None, x, y).backward())
        ref_opt.zero_grad()
    for a, b in zip(model.parameters(), ref.parameters()):
        assert torch.equal(a, b)


def test_rho_can_change_between_steps() -> None:
    model = make_model()
    x, y = make_data()
    opt = SAM(model.parameters(), torch.optim.SGD, rho=0.1, lr=0.1)
    for rho in (0.1, 0.5):
        opt.rho = rho
        assert all(g["rho"] == rho for g in opt.param_groups)
        before = [p.detach().clone() for p in model.parameters()]
        loss_of(model, None, x, y).backward()
        opt.first_step()
        norm = math.sqrt(sum(float(((p.detach() - w) ** 2).sum()) for p, w in zip(model.parameters(), before)))
        assert math.isclose(norm, rho, rel_tol=1e-9)
        opt.second_step(zero_grad=True)


def test_state_dict_round_trip_continues_identically() -> None:
    x, y = make_data()
    model = make_model()
    opt = SAM(model.parameters(), torch.optim.Adam, rho=0.05, every=2, lr=1e-2)

    def one(model: nn.Module, opt: SAM) -> None:
        loss_of(model, None, x, y).backward()
        opt.step(lambda: loss_of(model, None, x, y).backward())
        opt.zero_grad()

    for _ in range(3):
        one(model, opt)
    clone = copy.deepcopy(model)
    state = copy.deepcopy(opt.state_dict())
    resumed = SAM(clone.parameters(), torch.optim.Adam, rho=0.5, every=1, lr=1.0)
    resumed.load_state_dict(state)
    assert resumed.updates == 3 and resumed.every == 2 and resumed.rho == 0.05
    assert resumed.param_groups[0]["lr"] == 1e-2
    assert resumed.param_groups is resumed.base_optimizer.param_groups
    for _ in range(4):
        one(model, opt)
        one(clone, resumed)
    for a, b in zip(model.parameters(), clone.parameters()):
        assert torch.equal(a, b)


def test_bad_input_is_named() -> None:
    params = make_model().parameters()
    with pytest.raises(ValueError, match=r"rho must be a finite number >= 0.*-0\.1"):
        SAM(params, torch.optim.SGD, rho=-0.1, lr=0.1)
    with pytest.raises(ValueError, match=r"every must be an integer >= 1.*0"):
        SAM(make_model().parameters(), torch.optim.SGD, every=0, lr=0.1)
    with pytest.raises(TypeError, match="torch.optim.Optimizer subclass"):
        SAM(make_model().parameters(), "adam", lr=0.1)  # type: ignore[arg-type]
    opt = SAM(make_model().parameters(), torch.optim.SGD, lr=0.1)
    with pytest.raises(ValueError, match="needs a closure"):
        opt.step()
    with pytest.raises(ValueError, match=r"keys \['base', 'sam'\]"):
        opt.load_state_dict({"state": {}, "param_groups": []})
    with pytest.raises(ValueError, match="rho must be"):
        opt.rho = float("nan")
