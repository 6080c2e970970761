"""compute_certificate's estimator and solver objects: names and objects agree, the keywords
of earlier versions still work and warn, bad objects are refused before any query."""

from __future__ import annotations

import inspect

import gymnasium as gym
import pytest
import torch

import safe_gym
from reach.deepreach import DeepReachSettings
from reach.ensemble import EnsembleSettings
from reach.ham_nn import HamNNSettings
from safe_gym.estimators import HamCA, HamNN, ModelBased, Sampled, as_estimator, make_estimator
from safe_gym.solvers import DeepReachSolver, GridSolver, as_solver

SHAPE = (7, 7, 5, 7, 5)


@pytest.fixture(scope="module")
def bicycle():
    return gym.make("safe_gym/Bicycle-v0")


def test_names_and_objects_give_the_same_value(bicycle):
    by_name = safe_gym.compute_certificate(bicycle, "ham-ca", GridSolver(SHAPE), verify=False, progress=False)
    by_object = safe_gym.compute_certificate(bicycle, HamCA(), GridSolver(SHAPE, accuracy="high"), verify=False,
                                             progress=False)
    x = by_name.problem.state_box.sample(200, generator=torch.Generator().manual_seed(0))
    assert torch.equal(by_name.value(x), by_object.value(x))
    assert by_object.method == "ham-ca" and by_object.provenance["grid_shape"] == list(SHAPE)
    assert by_object.provenance["solver"] == "grid" and by_object.provenance["deepreach"] is None


def test_the_keywords_of_earlier_versions_warn_and_mean_the_same(bicycle):
    new = safe_gym.compute_certificate(bicycle, Sampled(n_controls=40, seed=3), GridSolver(SHAPE), seed=3,
                                       verify=False, progress=False)
    with pytest.warns(DeprecationWarning, match=r"compute_certificate\(grid_shape=, n_controls=\) is deprecated.*"
                                                r"GridSolver"):
        old = safe_gym.compute_certificate(bicycle, "sampled", grid_shape=SHAPE, n_controls=40, seed=3, verify=False,
                                           progress=False)
    x = new.problem.state_box.sample(200, generator=torch.Generator().manual_seed(1))
    assert torch.equal(new.value(x), old.value(x))
    assert old.method_options == new.method_options == {"seed": 3, "n_controls": 40}


def test_a_drawing_estimator_by_name_draws_with_the_calls_seed(bicycle):
    cert = safe_gym.compute_certificate(bicycle, "sampled", GridSolver(SHAPE), seed=5, verify=False, progress=False)
    assert cert.method_options == {"seed": 5, "n_controls": 1000}


def test_an_old_compile_keyword_reaches_ham_nn_and_the_grid():
    from safe_gym.pipeline import _legacy

    with pytest.warns(DeprecationWarning, match=r"compute_certificate\(compile=\)"):
        method, solver, hooks = _legacy("ham-nn", "grid", 0, {"compile": False})
    assert method == HamNN(compile=False) and solver == GridSolver(compile=False) and hooks == {}


def test_a_sampled_certificate_rebuilds_its_policy_from_its_options(bicycle, tmp_path):
    cert = safe_gym.compute_certificate(bicycle, Sampled(n_controls=30, seed=2), GridSolver(SHAPE), verify=False,
                                        progress=False)
    again = safe_gym.Certificate.load(cert.save(tmp_path / "c.cert"), env=bicycle)
    x = cert.problem.state_box.sample(50, generator=torch.Generator().manual_seed(2))
    assert torch.equal(torch.as_tensor(cert.safe_action(x)), torch.as_tensor(again.safe_action(x)))


def test_objects_are_refused_with_what_is_available():
    with pytest.raises(ValueError, match="unknown method 'magic'.*ham-ca.*estimator object"):
        as_estimator("magic")
    with pytest.raises(ValueError, match="unknown solver 'fast'.*grid, deepreach"):
        as_solver("fast")
    with pytest.raises(TypeError, match="grid_shape must be a sequence"):
        GridSolver("21x21")
    with pytest.raises(ValueError, match=r"grid_shape\[1\] \(nodes\)"):
        GridSolver((7, 2))
    with pytest.raises(ValueError, match="n_controls"):
        Sampled(n_controls=0)
    with pytest.raises(TypeError, match="DeepReachSettings"):
        DeepReachSolver({"width": 64})
    with pytest.raises(ValueError, match="accuracy must be one of"):
        GridSolver(SHAPE, accuracy="extreme")  # when made: not after a learned estimator's data


def test_verify_refuses_an_unknown_backend_before_any_rollout(bicycle):
    cert = safe_gym.compute_certificate(bicycle, solver=GridSolver(SHAPE), verify=False, progress=False)
    with pytest.raises(ValueError, match="backend must be one of"):
        safe_gym.verify(cert, bicycle, safe_gym.VerifySettings(n_samples=30_000), backend="threads", progress=False)


def test_verify_takes_the_settings_of_its_rollouts(bicycle):
    settings = safe_gym.VerifySettings(n_samples=3_000, epsilons=(0.05,), seed=3)
    cert = safe_gym.compute_certificate(bicycle, solver=GridSolver(SHAPE), verify=settings, progress=False)
    by_hand = safe_gym.verify(safe_gym.compute_certificate(bicycle, solver=GridSolver(SHAPE), verify=False,
                                                           progress=False), bicycle, settings, progress=False)
    assert cert.epsilon == 0.05 and cert.threshold == by_hand.threshold
    assert [r.samples for r in cert.verification] == [3_000]
    with pytest.raises(ValueError, match="VerifySettings"):
        safe_gym.compute_certificate(bicycle, solver=GridSolver(SHAPE), verify="yes", progress=False)


def test_settings_stand_for_their_objects():
    assert as_estimator(HamNNSettings(n_states=10)) == HamNN(HamNNSettings(n_states=10))
    assert as_estimator(EnsembleSettings(n_models=2)) == ModelBased(EnsembleSettings(n_models=2))
    assert as_estimator("ham-ca-axis").name == "ham-ca-axis" and as_estimator("ham-ca").name == "ham-ca"
    assert as_solver(DeepReachSettings(width=8)) == DeepReachSolver(DeepReachSettings(width=8))
    assert as_solver("grid") == GridSolver() and as_solver(GridSolver(SHAPE)).shape == SHAPE


def test_a_grid_of_the_wrong_rank_is_refused_before_any_query(bicycle):
    with pytest.raises(ValueError, match=r"grid_shape \(7, 7\) has 2 axes for a 5-D state"):
        safe_gym.compute_certificate(bicycle, solver=GridSolver((7, 7)), progress=False)


def test_an_env_stating_no_whole_number_of_verification_rollouts_is_refused_before_any_query(bicycle):
    for bad, error in ((0, ValueError), (2.5, ValueError), ("many", TypeError)):
        bicycle.unwrapped.verify_samples = bad
        with pytest.raises(error, match=r"BicycleEnv.verify_samples \(verification rollouts\) must be an integer"):
            safe_gym.compute_certificate(bicycle, solver=GridSolver((7, 7)), progress=False)


def test_trained_estimators_are_not_built(bicycle):
    problem = safe_gym.problem_from_env(bicycle)
    for name in ("ham-nn", "mb"):
        with pytest.raises(ValueError, match=f"a {name} estimator is trained, not built"):
            make_estimator(name, bicycle, problem)
    assert make_estimator("sampled", bicycle, problem, n_controls=5, seed=1).controls.shape == (5, 2)


def test_compute_certificate_takes_objects_not_a_tower_of_keywords():
    params = inspect.signature(safe_gym.compute_certificate).parameters.values()
    named = [p for p in params if p.kind is not inspect.Parameter.VAR_KEYWORD]
    assert len(named) <= 9, [p.name for p in named]  # env, method, solver and six of the call's own
