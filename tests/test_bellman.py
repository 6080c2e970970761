"""FVI and D-FVI, the paper's value-iteration baselines: the target and losses by hand, the control
grid, the discount's annealing, training through DeepReach's loop, and a certificate from them."""

import math

import pytest
import torch

from reach import Box, ReachProblem
from reach.deepreach import DeepReachSettings, NeuralValue, train_value
from reach.deepreach.bellman import BellmanObjective, Recorded, bellman_target, box_projection, target_from_flows
from reach.hamiltonian.sampled import control_grid
from reach.nets import SIREN


def dubins_problem():
    """A Dubins car at 1 m/s, x = (px, py, heading), turn rate in [-1, 1]; avoid the unit disc."""
    return ReachProblem(Box((-3.0, -3.0, -math.pi), (3.0, 3.0, math.pi)), Box((-1.0,), (1.0,)),
                        lambda x: torch.linalg.vector_norm(x[:, :2], dim=1) - 1.0, horizon=1.0, periodic_dims=(2,))


def along_u(x, u):
    """x' = u: the flow is the control."""
    return u.to(x.dtype)


class LineValue:
    """V(x, tau) = w x + tau with a weight to differentiate, and l(x) = 10 + x."""

    def __init__(self):
        self.w = torch.tensor(1.0, dtype=torch.float64, requires_grad=True)

    def raw(self, x, tau):
        return self.w * x[:, 0] + tau

    def failure_margin(self, x):
        return 10.0 + x[:, 0]


CONTROLS = torch.tensor([[-1.0], [1.0]], dtype=torch.float64)
X = torch.tensor([[0.5], [0.5]], dtype=torch.float64)
TAU = torch.tensor([1.0, 0.05], dtype=torch.float64)


def test_the_target_by_hand():
    v = LineValue()
    y = bellman_target(v.raw, v.failure_margin, along_u, CONTROLS, X, TAU, dt=0.1)
    # tau = 1: the best of x -+ 0.1 is 0.6, V(0.6, 0.9) = 1.5 < l = 10.5. tau = 0.05 < dt: a step of
    # 0.05 to 0.55, V(0.55, 0) = 0.55.
    assert y.tolist() == pytest.approx([1.5, 0.55])
    y.sum().backward()  # the target is the live network: its gradient is not stopped
    assert v.w.grad == pytest.approx(0.6 + 0.55)
    low = bellman_target(v.raw, lambda x: x[:, 0] - 0.2, along_u, CONTROLS, X, TAU, dt=0.1)
    assert low.tolist() == pytest.approx([0.3, 0.3])  # l wins where it is the smaller


def test_fvi_and_dfvi_losses_by_hand():
    v = LineValue()
    fvi = BellmanObjective(along_u, CONTROLS, dt=0.1)
    x, tau = X[:1], TAU[:1]
    assert float(fvi.loss(v, x, tau, 0.0).detach()) == pytest.approx(0.0)  # V(0.5, 1) = 1.5 = y
    dfvi = BellmanObjective(along_u, CONTROLS, dt=0.1, gamma=0.9)
    # |1.5 - (0.1 * 10.5 + 0.9 * 1.5)| = 0.9
    assert float(dfvi.loss(v, x, tau, 0.0).detach()) == pytest.approx(0.9)


def test_the_target_from_recorded_flows_by_hand():
    v = LineValue()
    f = torch.tensor([[[-1.0], [1.0], [3.0]], [[-1.0], [1.0], [3.0]]], dtype=torch.float64)  # K = 3 branches each
    y = target_from_flows(v.raw, v.failure_margin, X, f, TAU, dt=0.1)
    # tau = 1: the best branch moves x by 0.3 to 0.8, V(0.8, 0.9) = 1.7; tau = 0.05: 0.15 to 0.65, V = 0.65
    assert y.tolist() == pytest.approx([1.7, 0.65])
    by_controls = bellman_target(v.raw, v.failure_margin, along_u, torch.tensor([[-1.0], [1.0], [3.0]]), X, TAU, 0.1)
    assert torch.equal(y, by_controls)  # the black box's flows, recorded: the same target


def test_recorded_transitions_are_what_fvi_trains_on():
    x = torch.tensor([[0.0], [1.0], [2.0]])
    flows = torch.stack([x * 0 - 1, x * 0 + 1], 1)  # [3, 2, 1]
    rule = BellmanObjective(Recorded(x, flows, dt=0.1), None)
    assert rule.draws and rule.dt == 0.1
    drawn = rule.draw(50, torch.Generator().manual_seed(0), "cpu")
    assert drawn.shape == (50, 1) and set(drawn[:, 0].tolist()) <= {0.0, 1.0, 2.0}
    assert torch.equal(rule._drawn, flows[(drawn[:, 0]).long()])  # each drawn state with its own branches
    nan = flows.clone()
    nan[1, 0, 0] = float("nan")
    for bad in (dict(x=x[0], flows=flows, dt=0.1), dict(x=x, flows=flows[:2], dt=0.1), dict(x=x, flows=flows, dt=0),
                dict(x=x, flows=nan, dt=0.1)):
        with pytest.raises(ValueError):
            Recorded(**bad)


def test_fvi_trains_on_recorded_transitions_through_deepreach(tmp_path):
    p = dubins_problem()
    gen = torch.Generator().manual_seed(5)
    x = p.state_box.sample(500, generator=gen)
    turn = control_grid(p, 3)  # the branches: each state under the three turn rates
    flows = torch.stack([torch.stack([torch.cos(x[:, 2]), torch.sin(x[:, 2]), u.expand(len(x))], 1)
                         for u in turn[:, 0]], 1)
    s = DeepReachSettings(width=32, hidden_layers=2, numpoints=200, pretrain_iters=10, counter_end=100,
                          iterations=150, lr=1e-4, lr_decay=1.0, checkpoint_every=50, value_scale=50.0,
                          objective="fvi")
    tau = torch.rand(500, generator=gen)

    def bellman_error(value):  # FVI's loss on every recorded state
        y = target_from_flows(value.raw, p.margin, x, flows, tau, 0.05, box_projection(p))
        return float((value.raw(x, tau) - y).abs().mean().detach())

    torch.manual_seed(0)
    before = NeuralValue(SIREN(5, 32, 2), p.state_box.low, p.state_box.high, p.horizon, 50.0, p.periodic_dims,
                         failure_margin=p.margin)
    v = train_value(p, None, s, progress=False, flows=Recorded(x, flows, dt=0.05))
    assert bellman_error(v) < 0.5 * bellman_error(before)
    assert torch.equal(v.value(x, t=1.0), p.margin(x).to(v.value(x, t=1.0).dtype))


def test_the_discount_anneals_from_first_to_last():
    o = BellmanObjective(along_u, CONTROLS, gamma=(0.99, 0.999))
    assert [o.discount(p) for p in (0.0, 0.5, 1.0, 2.0)] == pytest.approx([0.99, 0.9945, 0.999, 0.999])
    assert BellmanObjective(along_u, CONTROLS).discount(0.5) is None
    for bad in (dict(gamma=1.0), dict(gamma=(0.9,)), dict(dt=0.0), dict(controls=torch.zeros(0, 1))):
        with pytest.raises(ValueError):
            BellmanObjective(along_u, **{"controls": CONTROLS, **bad})


def test_the_paper_car_control_grid():
    car = ReachProblem(Box((-1.0,), (1.0,)), Box((-math.pi / 10, -18794.0), (math.pi / 10, 5600.0)),
                       lambda x: x[:, 0], horizon=1.0)
    nodes = control_grid(car, 6)  # what DeepReachSettings(bellman_nodes=6) gives FVI
    assert nodes.shape == (36, 2)
    deltas = sorted(set(nodes[:, 0].tolist()))
    forces = sorted(set(nodes[:, 1].tolist()))
    assert deltas == pytest.approx([-math.pi / 10 + i * (math.pi / 5) / 5 for i in range(6)])
    assert forces == pytest.approx([-18794.0 + j * 24394.0 / 5 for j in range(6)])


def test_fvi_and_dfvi_train_through_deepreach_and_keep_the_boundary_condition(tmp_path):
    def dubins_flows(x, u):
        return torch.stack([torch.cos(x[:, 2]), torch.sin(x[:, 2]), u[:, 0].to(x.dtype)], 1)

    p = dubins_problem()
    x = p.state_box.sample(1000, generator=torch.Generator().manual_seed(3))
    tau = torch.rand(1000, generator=torch.Generator().manual_seed(4))
    for objective in ("fvi", "dfvi"):
        s = DeepReachSettings(width=32, hidden_layers=2, numpoints=400, pretrain_iters=10, counter_end=100,
                              iterations=200, lr=1e-4, lr_decay=1.0, checkpoint_every=50, value_scale=50.0,
                              objective=objective, bellman_dt=0.05, bellman_nodes=3)
        rule = BellmanObjective(dubins_flows, control_grid(p, 3), 0.05, s.gamma if objective == "dfvi" else None,
                                box_projection(p))
        torch.manual_seed(0)  # the initialisation train_value makes with seed 0
        before = NeuralValue(SIREN(5, 32, 2), p.state_box.low, p.state_box.high, p.horizon, 50.0, p.periodic_dims,
                             failure_margin=p.margin)
        start = float(rule.loss(before, x, tau, 1.0).detach())
        v = train_value(p, None, s, checkpoint=tmp_path / f"{objective}.ckpt", progress=False, flows=dubins_flows)
        assert float(rule.loss(v, x, tau, 1.0).detach()) < 0.5 * start  # held-out states: the Bellman error falls
        assert torch.equal(v.value(x, t=1.0), p.margin(x).to(v.value(x, t=1.0).dtype))  # V(x, T) = l exactly
        assert torch.isfinite(v.value(x, t=0.0)).all()
    with pytest.raises(ValueError, match="settings"):  # an FVI checkpoint does not resume DeepReach's objective
        train_value(p, lambda x, costate: torch.zeros(len(x)), DeepReachSettings(**{**s.__dict__, "objective": "hjb"}),
                    checkpoint=tmp_path / "dfvi.ckpt", progress=False)


def test_bad_bellman_settings_are_refused():
    for bad in (dict(objective="vi"), dict(bellman_dt=0.0), dict(bellman_dt=float("nan")), dict(bellman_nodes=1),
                dict(bellman_nodes=2.5), dict(gamma=(0.9, 1.0)), dict(gamma=(float("nan"), 0.9))):
        with pytest.raises(ValueError):
            DeepReachSettings(**bad)
    with pytest.raises(ValueError, match="pass flows="):
        train_value(dubins_problem(), None, DeepReachSettings(objective="fvi", iterations=1), progress=False)
    with pytest.raises(ValueError, match="gradient_penalty"):
        train_value(dubins_problem(), None, DeepReachSettings(objective="fvi", gradient_penalty=(0, 0, 1),
                                                              iterations=1), progress=False, flows=along_u)


def test_a_certificate_from_fvi_on_the_bicycle_black_box():
    import gymnasium as gym

    import safe_gym

    env = gym.make("safe_gym/Bicycle-v0")
    s = DeepReachSettings(width=16, hidden_layers=1, numpoints=64, pretrain_iters=2, counter_end=5, iterations=8,
                          checkpoint_every=4, objective="dfvi", bellman_nodes=2)
    cert = safe_gym.compute_certificate(env, solver=safe_gym.DeepReachSolver(s), verify=False, progress=False)
    assert cert.provenance["deepreach"]["objective"] == "dfvi"
    assert math.isfinite(cert.value_at([-4.0, 0.0, 1.0, 0.0, 0.0]))
    assert cert.safe_action_at([-4.0, 0.0, 1.0, 0.0, 0.0]).shape == (2,)  # Ham-CA's corners, as the paper's rule


def test_next_states_are_put_into_the_box():
    p = ReachProblem(Box((-1.0, -math.pi), (1.0, math.pi)), Box((-1.0,), (1.0,)), lambda x: x[:, 0], horizon=1.0,
                     periodic_dims=(1,))
    project = box_projection(p)
    out = project(torch.tensor([[1.5, math.pi + 0.25], [-3.0, -math.pi - 0.5], [0.2, 0.1]], dtype=torch.float64))
    want = torch.tensor([[1.0, -math.pi + 0.25], [-1.0, math.pi - 0.5], [0.2, 0.1]], dtype=torch.float64)
    assert torch.allclose(out, want)


def test_the_checkpoint_tags_of_the_objectives():
    from reach.deepreach.train import _tagged

    fvi = _tagged(DeepReachSettings(objective="fvi"))
    assert fvi["objective"] == "fvi" and "gamma" not in fvi  # FVI does not discount
    assert _tagged(DeepReachSettings(objective="fvi", gamma=(0.9, 0.9))) == fvi
    assert tuple(_tagged(DeepReachSettings(objective="dfvi"))["gamma"]) == (0.99, 0.999)
    with pytest.raises(ValueError, match="needs a Hamiltonian"):
        train_value(dubins_problem(), None, DeepReachSettings(iterations=1), progress=False)
