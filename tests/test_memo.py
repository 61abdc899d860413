"""spidp.shadow.memo: a call site's last result comes back only for the same bits without gradient."""
from typing import NamedTuple

import torch

from spidp.shadow.memo import remembered, same


class _Pair(NamedTuple):
    a: torch.Tensor
    b: float


def test_same_inputs_give_back_the_remembered_result():
    cache, calls = {}, []

    def compute(x):
        calls.append(1)
        return x * 2, [x + 1]

    x = torch.tensor([1.0, 2.0], dtype=torch.float64)
    first = remembered(cache, "site", (x, 3), lambda: compute(x))
    again = remembered(cache, "site", (x.clone(), 3), lambda: compute(x))
    assert len(calls) == 1 and torch.equal(first[0], again[0]) and torch.equal(first[1][0], again[1][0])
    again[0].add_(1.0)                                  # a caller that changes the result in place ...
    third = remembered(cache, "site", (x, 3), lambda: compute(x))
    assert len(calls) == 1 and torch.equal(third[0], x * 2)   # ... does not change what is remembered
    remembered(cache, "site", (x, 4), lambda: compute(x))      # another non-tensor input: computed again
    y = x.clone()
    y[0] = torch.nextafter(y[0], torch.tensor(2.0, dtype=torch.float64))
    remembered(cache, "site", (y, 4), lambda: compute(y))      # one bit off: computed again
    assert len(calls) == 3


def test_named_tuples_keep_their_type_as_inputs_and_results():
    """A NamedTuple input is remembered as one (so the same input hits), and a remembered
    NamedTuple result comes back as its own type."""
    cache, calls = {}, []
    x = _Pair(torch.tensor([1.0, 2.0], dtype=torch.float64), 0.5)

    def compute():
        calls.append(1)
        return _Pair(x.a * 2, x.b)

    first = remembered(cache, "site", (x,), compute)
    again = remembered(cache, "site", (_Pair(x.a.clone(), 0.5),), compute)
    assert len(calls) == 1 and isinstance(again, _Pair) and torch.equal(again.a, first.a) and again.b == 0.5


def test_gradients_and_other_call_sites_are_never_served_from_memory():
    cache, calls = {}, []
    x = torch.tensor([1.0], dtype=torch.float64, requires_grad=True)

    def compute(v):
        calls.append(1)
        return v * 3

    out = remembered(cache, "a", (x,), lambda: compute(x))
    assert out.requires_grad and not cache                     # an input with a gradient: nothing kept
    d = x.detach()
    remembered(cache, "a", (d,), lambda: compute(d))
    remembered(cache, "b", (d,), lambda: compute(d))           # another call site
    remembered(None, "a", (d,), lambda: compute(d))            # no cache: always computed
    assert len(calls) == 4


def test_same_compares_shape_dtype_and_values():
    a = torch.zeros(2, dtype=torch.float64)
    assert same(a, a.clone()) and not same(a, a.float()) and not same(a, a[None]) and not same(a, None)
    assert not same(torch.tensor([float("nan")]), torch.tensor([float("nan")]))
    assert not same(torch.tensor([0.0]), torch.tensor([-0.0])) and not same((0.0,), (-0.0,)) and same(-0.0, -0.0)
    obj = object()
    assert same((obj, 1.5, None), (obj, 1.5, None)) and not same((obj,), (object(),))


CHAIN = """\
# spidp: free movel[1].v bounds=[0.05, 0.8]
movej([0, -1.5708, 1.5708, -1.5708, -1.5708, 0], a=1.4, v=1.05)
movel(p[0.3, -0.4, 0.3, 0, 3.1416, 0], a=1.2, v=0.25)
movel(p[0.3, -0.3, 0.3, 0, 3.1416, 0], a=1.2, v=0.25)
sleep(0.5)
"""


def _iteration(world, free, v):
    values = {free.name: torch.tensor([[v]], dtype=torch.float64, requires_grad=True)}
    traj = world.shadow.forward(values, world.start_q.reshape(1, -1))
    traj.cycle_time.sum().backward()
    return traj, values[free.name].grad


def test_untouched_statements_are_reused_and_the_iteration_is_unchanged(monkeypatch):
    from spidp.app.api import load_job
    from spidp.app.job import JobOptions
    from spidp.shadow.program import ShadowProgram

    job = load_job("chain.script", JobOptions(write_program=False), text=CHAIN)
    world = job.world()
    fresh = load_job("chain.script", JobOptions(write_program=False), text=CHAIN).world()
    _iteration(world, job.free[0], 0.25)
    ran = []
    run = ShadowProgram._run
    monkeypatch.setattr(ShadowProgram, "_run", lambda self, b, args, state: ran.append(b.stmt.name) or run(self, b, args, state))
    computed = []
    for skill in {id(b.skill): b.skill for b in world.shadow.statements}.values():
        forward = skill.forward
        monkeypatch.setattr(skill, "forward", lambda stmt, *a, _f=forward: computed.append(stmt.index) or _f(stmt, *a))
    traj, grad = _iteration(world, job.free[0], 0.3)          # another v: only the first movel is recomputed ...
    assert len(ran) == 4 and computed == [world.shadow.statements[1].stmt.index]
    want, want_grad = _iteration(fresh, job.free[0], 0.3)      # ... and the iteration is that of a fresh job
    assert torch.equal(grad, want_grad) and torch.equal(traj.durations, want.durations)
    for a, b in zip(traj.segments, want.segments):
        assert torch.equal(a.q, b.q) and torch.equal(a.tcp, b.tcp) and torch.equal(a.end.q, b.end.q)
