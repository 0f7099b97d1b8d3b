"""The faster training step computes what the plain step computed (issue 27): losses and gradients equal up to
float rounding, checked against the plain step's own numbers and against independent formulas.

- the whole step: ``tests/reference_data/fit_step/step_reference.json`` holds the per-sample terms and gradients of
  three steps (single-view reference; the method with rollout rows; wrong coordinate with independent noise and a
  derangement) as the package computed them before the step was made faster (its generator script says how to
  regenerate it); today's step must give them to 1e-5 relative (float32 rounding, summed in another order);
- the objective: against Eq. (1) written out with the full-frame masks, values and gradients;
- frame replacement: bitwise the ``torch.where`` it replaced, values and gradients;
- the EMA's foreach update: bitwise the per-tensor update, over a network with float and integer buffers;
- the speed options that are config lines (AdamW ``fused``/``foreach``): the same parameters after steps, to
  float rounding.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import torch

from scvc_lightning.consistency import selective_consistency_loss
from scvc_lightning.sampling import replace_frames

REFERENCE = Path(__file__).parent / "reference_data" / "fit_step"


def _load_generator():
    """The reference's generator script, loaded by file path (the suite edits no sys.path)."""
    spec = importlib.util.spec_from_file_location("make_step_reference", REFERENCE / "make_step_reference.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_GENERATOR = _load_generator()
CASES, NUM_HEAD, step = _GENERATOR.CASES, _GENERATOR.NUM_HEAD, _GENERATOR.step

RELATIVE = 1e-5


@pytest.mark.parametrize("case", list(CASES))
def test_the_step_gives_the_plain_steps_losses_and_gradients(case):
    stored = json.loads((REFERENCE / "step_reference.json").read_text())["cases"][case]
    now = step(stored["options"])
    for term in ("supervised", "consistency"):
        assert now[term] == pytest.approx(stored[term], rel=RELATIVE, abs=1e-12), term
    assert now["grads"].keys() == stored["grads"].keys()
    for name, grad in stored["grads"].items():
        mine = now["grads"][name]
        scale = max(abs(v) for v in grad["head"] + [grad["sum_sq"] ** 0.5]) or 1.0
        assert mine["head"] == pytest.approx(grad["head"], rel=RELATIVE, abs=RELATIVE * scale), name
        assert mine["sum_sq"] == pytest.approx(grad["sum_sq"], rel=2 * RELATIVE, abs=1e-20), name
        assert len(mine["head"]) == min(NUM_HEAD, len(grad["head"]))


def plain_objective(d0, t0, dp, tp, s0, sp, sup, cons, lam, is_pair, unsupervised, sigma_data):
    """Eq. (1) per sample over full (B, T, ...) tensors with 0/1 frame masks: both sums over the same count."""
    w = lambda s: (s ** 2 + sigma_data ** 2) / (s * sigma_data) ** 2  # noqa: E731  (EDM's weight)
    shape = (1, -1) + (1,) * (d0.dim() - 2)
    mask = sup.to(d0.dtype).reshape(shape) * (~unsupervised).to(d0.dtype).reshape(*unsupervised.shape, 1, 1, 1)
    count = int(sup.sum()) * d0[0, 0].numel()
    dims = tuple(range(1, d0.dim()))
    err0 = w(s0) * (((d0 - t0) ** 2) * mask).sum(dims) / count
    errp = w(sp) * (((dp - tp) ** 2) * mask).sum(dims) / count
    dis = (((d0 - dp) ** 2) * cons.to(d0.dtype).reshape(shape)).sum(dims) / count
    pair = is_pair.to(d0.dtype)
    return pair * 0.5 * (err0 + errp) + (1 - pair) * err0, pair * lam * w(s0) * dis


@pytest.mark.parametrize("supervised", [[0, 0, 0, 1, 1, 1, 1], [0, 1, 0, 1, 1, 0, 1]])  # contiguous, scattered
def test_the_objective_is_eq_1_with_full_frame_masks(supervised):
    g = torch.Generator().manual_seed(0)
    b, t = 6, 7
    d0, t0, dp, tp = (torch.randn(b, t, 3, 2, 2, generator=g, dtype=torch.float64, requires_grad=i % 2 == 0)
                      for i in range(4))
    s0, sp = torch.rand(b, generator=g, dtype=torch.float64) + 0.1, torch.rand(b, generator=g, dtype=torch.float64)
    sup = torch.tensor(supervised, dtype=torch.bool)
    cons = sup & torch.tensor([0, 0, 0, 1, 1, 0, 0], dtype=torch.bool)
    is_pair = torch.tensor([1, 1, 0, 1, 0, 1], dtype=torch.bool)
    unsupervised = torch.zeros(b, t, dtype=torch.bool)
    unsupervised[2, 3] = unsupervised[4, 4] = True  # single-view rows only
    terms = selective_consistency_loss(d0, t0, dp, tp, s0, sigma_p=sp + 0.1, supervised_mask=sup,
                                       consistency_mask=cons, lambda_cv=1.5, sigma_data=0.5, is_pair=is_pair,
                                       unsupervised=unsupervised)
    sup_ref, cons_ref = plain_objective(d0, t0, dp, tp, s0, sp + 0.1, sup, cons, 1.5, is_pair, unsupervised, 0.5)
    torch.testing.assert_close(terms.supervised, sup_ref, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(terms.consistency, cons_ref, rtol=1e-12, atol=1e-14)
    mine = torch.autograd.grad(terms.loss.sum(), (d0, dp))
    reference = torch.autograd.grad((sup_ref + cons_ref).sum(), (d0, dp))
    for a, r in zip(mine, reference):
        torch.testing.assert_close(a, r, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("mask", [[1, 1, 1, 0, 0, 0, 0], [0, 1, 0, 1, 1, 0, 1], [0] * 7, [1] * 7])
def test_frame_replacement_is_the_where_it_replaced(mask):
    g = torch.Generator().manual_seed(1)
    x = torch.randn(4, 7, 3, 2, 2, generator=g, requires_grad=True)
    clean = torch.randn(4, 7, 3, 2, 2, generator=g, requires_grad=True)
    m = torch.tensor(mask, dtype=torch.bool)
    out = replace_frames(x, clean, m)
    reference = torch.where(m.reshape(1, -1, 1, 1, 1), clean, x)
    assert torch.equal(out, reference) and out.data_ptr() not in (x.data_ptr(), clean.data_ptr())
    weights = torch.randn(out.shape, generator=g)
    grads = [torch.autograd.grad((y * weights).sum(), (x, clean), allow_unused=True, materialize_grads=True)
             for y in (out, reference)]
    assert all(torch.equal(a, r) for a, r in zip(*grads))


def test_the_emas_foreach_update_is_the_per_tensor_update_bit_for_bit():
    from torch.optim.swa_utils import AveragedModel

    from scvc_lightning.callbacks.ema import WarmupEMA

    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(8, 16), torch.nn.BatchNorm1d(16), torch.nn.Linear(16, 3))
    ema = WarmupEMA(decay=0.99)
    per_tensor = AveragedModel(net, avg_fn=ema.average, use_buffers=True)
    grouped = AveragedModel(net, multi_avg_fn=ema.average_many, use_buffers=True)
    for _ in range(30):
        with torch.no_grad():
            for p in net.parameters():
                p.add_(torch.randn_like(p) * 0.1)
        net(torch.randn(4, 8))  # moves the batch-norm statistics and its integer counter
        per_tensor.update_parameters(net)
        grouped.update_parameters(net)
    a, b = per_tensor.state_dict(), grouped.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert not torch.equal(a["module.0.weight"], net[0].weight)  # an average, not a copy


@pytest.mark.parametrize("option", [{"fused": True}, {"foreach": True}])
def test_adamw_implementations_reach_the_same_parameters(option):
    torch.manual_seed(0)
    params = [torch.nn.Parameter(torch.randn(64, 32)), torch.nn.Parameter(torch.randn(32))]
    twins = [torch.nn.Parameter(p.detach().clone()) for p in params]
    plain = torch.optim.AdamW(params, lr=1e-3, weight_decay=0.01, foreach=False)
    other = torch.optim.AdamW(twins, lr=1e-3, weight_decay=0.01, **option)
    for i in range(20):
        grads = [torch.randn(p.shape, generator=torch.Generator().manual_seed(i)) for p in params]
        for ps, opt in ((params, plain), (twins, other)):
            for p, grad in zip(ps, grads):
                p.grad = grad.clone()
            opt.step()
    for p, q in zip(params, twins):
        torch.testing.assert_close(q, p, rtol=1e-6, atol=1e-7)
        assert not torch.equal(p, torch.randn(p.shape, generator=torch.Generator().manual_seed(0)))


def test_a_compiled_denoiser_gives_the_eager_losses_and_gradients():
    """model.compile traces the denoiser (the eager backend: the graph capture inductor compiles, without codegen)
    and keeps the state_dict's keys; its step is the eager step up to float rounding."""
    from scvc_testing import make_batch

    small_module = _GENERATOR.small_module

    def one_step(**options):
        module = small_module(lambda_cv=2.0, **options)
        module.setup("fit")
        out = module.pair_forward(make_batch(batch_size=8, num_rollout=3, seed=1),
                                  generator=torch.Generator().manual_seed(7), total_steps=None)
        out["terms"].loss.mean().backward()
        return module, out["terms"].loss.detach()

    eager, loss = one_step()
    compiled, compiled_loss = one_step(compile="eager")
    assert list(compiled.state_dict()) == list(eager.state_dict())
    torch.testing.assert_close(compiled_loss, loss, rtol=1e-5, atol=1e-7)
    for (name, p), (_, q) in zip(eager.named_parameters(), compiled.named_parameters()):
        torch.testing.assert_close(q.grad, p.grad, rtol=1e-4, atol=1e-6, msg=name)
    with pytest.raises(ValueError, match="compile='fast'"):
        small_module(compile="fast")
