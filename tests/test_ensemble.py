"""MB, the paper's model-based baseline: the robust Hamiltonian against its formula by hand,
the control-affine ensemble's fit on a linear system, its files, a certificate from it, and the
five-method table at toy size."""

import math

import gymnasium as gym
import pytest
import torch

import safe_gym
from reach import Box, ReachProblem
from reach.blackbox import flow
from reach.deepreach import DeepReachSettings
from reach.ensemble import Ensemble, EnsembleSettings, RobustHamiltonian, fit_ensemble, transitions
from reach.ham_nn import HamNNSettings
from reach.training import FitSettings
from safe_gym.compare import TABLE_I, Approach, compare
from safe_gym.verification import VerifySettings


def plane(n_controls=2):
    """x = (px, py), u in [-1, 1]^m, avoid the unit disc."""
    return ReachProblem(Box((-2.0, -2.0), (2.0, 2.0)), Box((-1.0,) * n_controls, (1.0,) * n_controls),
                        lambda x: torch.linalg.vector_norm(x[:, :2], dim=1) - 1.0, horizon=0.5)


class Moments:
    """An ensemble's (mu, sigma) by formula: mu = (u1, 2 + u2), sigma = (0.5, 0.1 + 0.2 u1^2)."""

    def moments(self, x, u):
        mu = torch.stack([u[:, 0], 2 + u[:, 1]], 1)
        sigma = torch.stack([torch.full_like(u[:, 0], 0.5), 0.1 + 0.2 * u[:, 0] ** 2], 1)
        return mu.to(x.dtype), sigma.to(x.dtype)


def test_robust_hamiltonian_is_the_formula_by_hand():
    h = RobustHamiltonian(Moments(), plane(), disturbance=2.0)
    x = torch.zeros(2, 2, dtype=torch.float64)
    p = torch.tensor([[1.0, -1.0], [-0.2, 3.0]], dtype=torch.float64)
    # p = (1, -1): corner u = (u1, u2) scores u1 - 1.0 (d1 = 1) - (2 + u2) - (0.2 + 0.4 u1^2) (d2 = 2 sigma2):
    # best u1 = 1, u2 = -1: 1 - 1 - 1 - 0.6 = -1.6.
    # p = (-0.2, 3): -0.2 u1 - 0.2 + 3 (2 + u2) - 3 (0.2 + 0.4 u1^2): u1 = -1, u2 = 1: 0.2 - 0.2 + 9 - 1.8 = 7.2.
    value, control = h.evaluate(x, p)
    assert value.tolist() == pytest.approx([-1.6, 7.2])
    assert control.tolist() == [[1.0, -1.0], [-1.0, 1.0]]
    # dissipation: the largest |mu_i| + d_i over the corners: (1 + 1, 3 + 2 * 0.3)
    assert h.dissipation(x).reshape(-1).tolist() == pytest.approx([2.0, 3.6] * 2)
    # no disturbance: the mean model's corner Hamiltonian
    plain = RobustHamiltonian(Moments(), plane(), disturbance=0.0)
    assert plain(x, p).tolist() == pytest.approx([1 - 1, 0.2 + 9])


def test_the_frozen_form_agrees_with_the_direct_one():
    h = RobustHamiltonian(Moments(), plane(), disturbance=1.0)
    states = torch.rand(12, 2, dtype=torch.float64)
    p = torch.randn(12, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    frozen = h.frozen(states, (3, 4))
    assert torch.allclose(frozen.hamiltonian([q.reshape(3, 4) for q in p.unbind(1)]).reshape(-1), h(states, p))
    assert torch.allclose(torch.stack([a.reshape(-1) for a in frozen.dissipation()], 1), h.dissipation(states))


class LinearBox:
    """x' = A x + B u, one Euler step of 0.01 s: control-affine, so a CA net can fit it."""

    state_dim, control_dim, dt = 2, 2, 0.01
    A = torch.tensor([[0.0, 1.0], [-1.0, -0.5]], dtype=torch.float64)
    B = torch.tensor([[1.0, 0.0], [0.5, 2.0]], dtype=torch.float64)

    def step(self, x, u):
        return x + self.dt * (x @ self.A.T + u @ self.B.T), self.dt


def test_the_ensemble_learns_a_linear_control_affine_system():
    problem, box = plane(), LinearBox()
    x, u, f = transitions(box, problem, 6000, seed=1)
    assert torch.allclose(f, x @ LinearBox.A.T + u @ LinearBox.B.T)
    settings = EnsembleSettings(n_models=3, width=32, n_samples=6000,
                                fit=FitSettings(epochs=40, batch_size=256, lr=3e-3, patience=40))
    ensemble = fit_ensemble(x, u, f, problem, settings, progress=False)
    test = problem.state_box.sample(500, generator=torch.Generator().manual_seed(9), dtype=torch.float64)
    controls = problem.control_box.sample(500, generator=torch.Generator().manual_seed(8), dtype=torch.float64)
    mu, sigma = ensemble.moments(test, controls)
    truth = flow(box, problem, test, controls)
    scale = truth.abs().mean()
    assert (mu - truth).abs().mean() < 0.1 * scale
    assert sigma.mean() < 0.1 * scale
    assert len(ensemble.info["fits"]) == 3


def test_the_ensemble_round_trips_through_its_file(tmp_path):
    problem, box = plane(), LinearBox()
    x, u, f = transitions(box, problem, 400, seed=0)
    ensemble = fit_ensemble(x, u, f, problem, EnsembleSettings(n_models=2, width=8, n_samples=400,
                                                               fit=FitSettings(epochs=1, batch_size=100)),
                            progress=False)
    name = ensemble.save(tmp_path)
    back = Ensemble.load(tmp_path)
    assert (tmp_path / name).exists() and back.info == ensemble.info
    for a, b in zip(ensemble.moments(x[:50], u[:50]), back.moments(x[:50], u[:50])):
        assert torch.equal(a, b)


def test_a_file_that_is_not_an_ensemble_is_refused(tmp_path):
    with pytest.raises(ValueError, match="no ensemble was saved"):
        Ensemble.load(tmp_path)
    (tmp_path / "mb_ensemble.safetensors").write_text("not a safetensors file")
    with pytest.raises(ValueError, match="not an ensemble file"):
        Ensemble.load(tmp_path)
    assert (tmp_path / "mb_ensemble.safetensors").read_text() == "not a safetensors file"  # left as it was


def test_bad_transitions_are_refused():
    problem = plane()
    x, u, f = transitions(LinearBox(), problem, 100, seed=0)
    bad = f.clone()
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match="f contains NaN"):
        fit_ensemble(x, u, bad, problem, progress=False)
    with pytest.raises(ValueError, match=r"u must have shape \[B, 2\]"):
        fit_ensemble(x, u[:, :1], f, problem, progress=False)
    with pytest.raises(ValueError, match="batch sizes differ"):
        fit_ensemble(x, u[:50], f, problem, progress=False)


@pytest.mark.parametrize("bad, message", [({"n_models": 1}, "n_models"), ({"subset": 0.0}, "subset"),
                                          ({"disturbance": -1.0}, "disturbance"), ({"n_samples": 3}, "n_samples")])
def test_bad_ensemble_settings_are_refused(bad, message):
    with pytest.raises(ValueError, match=message):
        EnsembleSettings(**bad)


TINY_MB = EnsembleSettings(n_models=2, width=16, n_samples=3000, fit=FitSettings(epochs=2, batch_size=256))


def test_an_mb_certificate_takes_the_black_box_corners_as_its_policy(tmp_path):
    env = gym.make("safe_gym/Bicycle-v0")
    cert = safe_gym.compute_certificate(env, TINY_MB, safe_gym.GridSolver((7, 7, 5, 7, 5)), verify=False,
                                        progress=False, work_dir=tmp_path / "mb")
    assert cert.method == "mb" and cert.policy_spec == {"method": "ham-ca", "options": {}}
    assert cert.provenance["mb"]["settings"]["n_models"] == 2 and (tmp_path / "mb" / "mb_ensemble.safetensors").exists()
    cert.save(tmp_path / "cert")
    back = safe_gym.Certificate.load(tmp_path / "cert", env=env)
    states = torch.tensor([[-4.0, 0.0, 1.0, 0.0, 0.0], [3.0, 3.0, 2.0, 1.0, 0.1]], dtype=torch.float64)
    assert torch.allclose(back.value(states), cert.value(states))
    assert back.policy(states).shape == (2, 2)


def test_mb_is_refused_where_it_cannot_be_built():
    env = gym.make("safe_gym/Bicycle-v0")
    from safe_gym.estimators import make_estimator
    from safe_gym.problem import problem_from_env

    with pytest.raises(ValueError, match="trained, not built"):
        make_estimator("mb", env, problem_from_env(env, called="test"))
    cert = safe_gym.compute_certificate(env, solver=safe_gym.GridSolver((5, 5, 3, 5, 3)), verify=False, progress=False)
    with pytest.raises(ValueError, match="black-box estimator"):
        cert.with_policy("mb")


def test_the_five_method_table_at_toy_size(tmp_path):
    """Table I's five approaches through one call, each verified alike; a rerun reads them back."""
    env = gym.make("safe_gym/Bicycle-v0")
    deepreach = DeepReachSettings(width=16, hidden_layers=1, numpoints=100, pretrain_iters=5, counter_end=20,
                                  iterations=25, lr=1e-3, checkpoint_every=10, bellman_nodes=2)
    ham_nn = HamNNSettings(n_states=1000, n_controls=20, chunk_states=1000, fit=FitSettings(epochs=1, batch_size=256))
    approaches = [a if a.name != "MB" else Approach("MB", TINY_MB) for a in TABLE_I]
    settings = VerifySettings(n_samples=2500, epsilons=(1e-2,))
    rows = compare(env, approaches, deepreach=deepreach, ham_nn=ham_nn, verification=settings, work_dir=tmp_path,
                   progress=False)
    assert [r["name"] for r in rows] == ["Ham-NN", "Ham-CA", "FVI", "D-FVI", "MB"]
    for row in rows:
        assert 0 <= row["mu"][0.01] <= 100 and math.isfinite(row["delta"][0.01])
        assert row["training_seconds"] > 0 and row["verification_seconds"] > 0
        cert = safe_gym.Certificate.load(row["certificate"])
        assert cert.provenance["deepreach"]["objective"] == row["approach"]["objective"]
    again = compare(env, approaches, deepreach=deepreach, ham_nn=ham_nn, verification=settings, work_dir=tmp_path,
                    progress=False)
    assert [r["mu"] for r in again] == [r["mu"] for r in rows]
    with pytest.raises(ValueError, match="other settings"):
        compare(env, approaches[:1], deepreach=DeepReachSettings(width=8, hidden_layers=1, numpoints=100,
                                                                 pretrain_iters=5, counter_end=20, iterations=25),
                ham_nn=ham_nn, verification=settings, work_dir=tmp_path, progress=False)
    with pytest.raises(ValueError, match="distinct names"):
        compare(env, [approaches[1], approaches[1]], deepreach=deepreach, verification=settings, progress=False)
