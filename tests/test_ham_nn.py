"""Ham-NN: Algorithm 1's collection, H_nu and u_psi, the pipeline and its files."""

import json
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
import torch

import safe_gym
from reach import Box, ReachProblem
from reach.dataset import CollectSettings, Dataset, collect, label_transitions
from reach.ham_nn import HamNNSettings, control_grid, learn_control, learn_hamiltonian
from reach.hamiltonian import CornerHamiltonian
from reach.hamiltonian.neural import (
    NeuralHamiltonian,
    margin_weights,
    normalise_controls,
    train_control,
    train_hamiltonian,
    unnormalise_controls,
)
from reach.parallel import Processes
from reach.training import FitSettings, fit, validation_split


class DoubleIntegrator:
    """x' = (x2, u): a black box whose Hamiltonian is p1 x2 + |p2| (u in [-1, 1])."""

    state_dim, control_dim, dt = 2, 1, 0.01

    def __init__(self, fail_after: int | None = None):
        self.calls, self.fail_after = 0, fail_after

    def step(self, x, u):
        self.calls += 1
        if self.fail_after is not None and self.calls > self.fail_after:
            raise KeyboardInterrupt("simulated interrupt")
        return x + self.dt * torch.stack([x[:, 1], u[:, 0]], 1), self.dt


PROBLEM = ReachProblem(Box((-1.0, -1.0), (1.0, 1.0)), Box((-1.0,), (1.0,)), lambda x: x[:, 0], horizon=1.0)


def exact_h(x, p):
    return p[:, 0] * x[:, 1] + p[:, 1].abs()


def small(tmp_path, name="d", **kw):
    labels = dict(n_states=600, n_controls=50, seed=3, chunk_states=100)
    labels.update({k: kw.pop(k) for k in list(kw) if k in CollectSettings.__dataclass_fields__})
    return collect(DoubleIntegrator(), PROBLEM, CollectSettings(**labels), out_dir=tmp_path / name,
                   **{"progress": False, **kw})


def same(a: Dataset, b: Dataset) -> bool:
    return all(torch.equal(getattr(a, k), getattr(b, k)) for k in ("x", "p", "p_norm", "h", "u", "flow_abs_max"))


def test_collection_labels_are_black_box_maxima(tmp_path):
    d = small(tmp_path, refine_steps=0)
    assert len(d) == 600 and torch.allclose(torch.linalg.vector_norm(d.p, dim=1), torch.ones(600, dtype=d.p.dtype))
    # Algorithm 1 labels never exceed the true maximum and lie close below it with 50 draws.
    gap = exact_h(d.x, d.p) - d.h
    assert gap.min() > -1e-12 and gap.max() < 0.5 and gap.mean() < 0.05
    # The pattern search reaches the vertex: labels exact up to the Euler step's rounding.
    polished = small(tmp_path, "polished")
    assert (exact_h(polished.x, polished.p) - polished.h).abs().max() < 1e-9
    assert torch.equal(polished.u.abs(), torch.ones_like(polished.u)) or \
        (polished.p[:, 1].abs()[polished.u[:, 0].abs() < 1] < 1e-9).all()


def test_collection_resumes_exactly_after_an_interrupt(tmp_path):
    whole = small(tmp_path, "whole")
    with pytest.raises(KeyboardInterrupt):  # dies inside the third chunk
        collect(DoubleIntegrator(fail_after=2 * 9 + 3), PROBLEM, CollectSettings(600, 50, 3, chunk_states=100),
                out_dir=tmp_path / "cut", progress=False)
    written = sorted(p.name for p in (tmp_path / "cut").glob("chunk_*.safetensors"))
    assert written == ["chunk_00000.safetensors", "chunk_00001.safetensors"]
    with pytest.raises(ValueError, match="missing or incomplete"):
        Dataset.load(tmp_path / "cut")
    # the cut run's clock is in its manifest, written after each chunk
    first = json.loads((tmp_path / "cut" / "manifest.json").read_text())["info"]
    assert first["chunks_last_run"] == 2 and first["seconds_total"] == first["seconds_last_run"] > 0
    resumed = small(tmp_path, "cut")
    assert same(whole, resumed)
    # the resumed run labelled four chunks; the clock counts the cut run's two too
    assert resumed.info["chunks_last_run"] == 4
    assert resumed.info["seconds_total"] == pytest.approx(first["seconds_total"] + resumed.info["seconds_last_run"])
    assert same(whole, small(tmp_path, "again"))  # same seed, same data
    assert not torch.equal(whole.x, small(tmp_path, "other", seed=4).x)
    with pytest.raises(ValueError, match="other arguments"):
        small(tmp_path, "whole", n_controls=51)


def test_face_fraction_moves_states_towards_the_faces(tmp_path):
    def near_a_face(x, depth=0.05):  # within depth * width (2) of -1 or 1 in some coordinate
        return ((1 - x.abs()) <= depth * 2 + 1e-12).any(dim=1).double().mean()

    uniform = small(tmp_path, "uniform", n_states=2000, chunk_states=500)
    faces = small(tmp_path, "faces", n_states=2000, chunk_states=500, face_fraction=0.5)
    # uniform: 1 - 0.9^2 = 19 % near a face; half the states moved (3/4 of those in at least one coordinate)
    assert abs(float(near_a_face(uniform.x)) - 0.19) < 0.03
    assert abs(float(near_a_face(faces.x)) - (0.5 * 0.19 + 0.5 * (0.75 + 0.25 * 0.19))) < 0.04
    assert bool(((faces.x >= -1) & (faces.x <= 1)).all())
    assert torch.equal(faces.x[:500], small(tmp_path, "faces2", n_states=500, chunk_states=500,
                                            face_fraction=0.5).x)  # seeded by (seed, chunk) like the rest
    periodic = ReachProblem(Box((-1.0, -1.0), (1.0, 1.0)), Box((-1.0,), (1.0,)), lambda x: x[:, 0], horizon=1.0,
                            periodic_dims=(1,))
    d = collect(DoubleIntegrator(), periodic, CollectSettings(2000, 10, 0, face_fraction=1.0), out_dir=tmp_path / "p",
                progress=False)
    assert abs(float(((1 - d.x[:, 1].abs()) <= 0.1).double().mean()) - 0.1) < 0.03  # a periodic axis has no faces
    with pytest.raises(ValueError, match="face_fraction"):
        small(tmp_path, "bad", face_fraction=1.5)


def test_process_pool_gives_the_same_dataset(tmp_path):
    local = small(tmp_path, "local", n_states=200)
    pooled = small(tmp_path, "pool", n_states=200, backend="process")
    assert same(local, pooled)
    assert same(local, small(tmp_path, "three", n_states=200, backend=Processes(workers=3)))
    with pytest.raises(TypeError, match="CollectSettings"):
        collect(DoubleIntegrator(), PROBLEM, 200, out_dir=tmp_path / "old")  # the counts as numbers: refused by name


def test_given_states_and_gradients_keep_their_norms(tmp_path):
    x = PROBLEM.state_box.sample(300, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    g = torch.randn(300, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(1)) * 3
    d = small(tmp_path, n_states=300, states=x, gradients=g)
    assert torch.equal(d.x, x)
    assert torch.allclose(d.p * d.p_norm[:, None], g)
    with pytest.raises(ValueError, match="zero vector"):
        small(tmp_path, "zero", n_states=300, states=x, gradients=g * 0)
    with pytest.raises(ValueError, match="shape"):
        small(tmp_path, "short", n_states=300, states=x[:10])


@pytest.mark.parametrize("architecture", ["support", "mlp"])
def test_homogeneity_is_exact(tmp_path, architecture):
    d = small(tmp_path, n_states=200)
    net, _ = train_hamiltonian(d, PROBLEM, (16,), FitSettings(epochs=1), architecture=architecture, progress=False)
    h = NeuralHamiltonian(net, PROBLEM.control_box)
    x, p = d.x[:50], torch.randn(50, 2, dtype=torch.float64)
    assert torch.equal(h(x, 4 * p), 4 * h(x, p))  # a power of two: exact in floating point
    assert torch.equal(h(x, torch.zeros_like(p)), torch.zeros(50, dtype=torch.float64))


def test_support_net_fits_a_known_hamiltonian(tmp_path):
    d = small(tmp_path, n_states=20_000, chunk_states=5000)
    net, history = train_hamiltonian(d, PROBLEM, (32, 32), FitSettings(epochs=15, batch_size=256, lr=3e-3),
                                     vertices=2, progress=False)
    h = NeuralHamiltonian(net, PROBLEM.control_box)
    gen = torch.Generator().manual_seed(9)
    x = PROBLEM.state_box.sample(5000, generator=gen, dtype=torch.float64)
    p = torch.randn(5000, 2, generator=gen, dtype=torch.float64)
    p = p / torch.linalg.vector_norm(p, dim=1, keepdim=True)
    rmse = float((h(x, p) - exact_h(x, p)).pow(2).mean().sqrt())
    assert rmse < 0.02, rmse  # H ranges over [-1.4, 2]
    assert history["best_val_loss"] < 4e-4
    # Dissipation from the learned vertices: max |f_i| = (|x2|, 1) within the fit.
    alpha = h.dissipation(x)
    assert (alpha[:, 0] - x[:, 1].abs()).abs().max() < 0.1 and (alpha[:, 1] - 1).abs().max() < 0.1


def test_u_psi_learns_the_maximising_control(tmp_path):
    d = small(tmp_path, n_states=5000, chunk_states=5000)
    h_net, _ = train_hamiltonian(d, PROBLEM, (16,), FitSettings(epochs=1), progress=False)
    u_net, _ = train_control(d, PROBLEM, (32, 32), FitSettings(epochs=20, batch_size=128, lr=3e-3), progress=False)
    h = NeuralHamiltonian(h_net, PROBLEM.control_box, u_net)
    x = d.x[:2000]
    p = torch.stack([torch.zeros(2000, dtype=torch.float64), torch.where(d.x[:2000, 0] > 0, 1.0, -1.0)], 1)
    u = h.optimal_control(x, p)[:, 0]
    assert (u.abs() <= 1).all()  # clipped to the box
    assert ((u > 0) == (p[:, 1] > 0)).float().mean() > 0.97  # bang-bang on sign(p2)
    z = torch.tensor([[-1.0], [0.25], [1.0]], dtype=torch.float64)
    assert torch.equal(normalise_controls(z, PROBLEM.control_box), torch.tensor([[-10.0], [2.5], [10.0]],
                                                                                dtype=torch.float64))
    assert torch.allclose(unnormalise_controls(normalise_controls(z, PROBLEM.control_box), PROBLEM.control_box), z)
    with pytest.raises(RuntimeError, match="no u_psi"):
        NeuralHamiltonian(h_net, PROBLEM.control_box).optimal_control(x, p)


def test_training_resumes_from_its_checkpoint(tmp_path):
    torch.manual_seed(0)
    inputs = torch.randn(2000, 3)
    targets = inputs.sum(1, keepdim=True) ** 2
    settings = FitSettings(epochs=4, batch_size=100)

    def model():
        torch.manual_seed(1)
        return torch.nn.Sequential(torch.nn.Linear(3, 16), torch.nn.ReLU(), torch.nn.Linear(16, 1))

    calls = {"n": 0}

    def loss(pred, target, weight, limit=None):
        calls["n"] += 1
        if limit is not None and calls["n"] > limit:
            raise KeyboardInterrupt
        return ((pred - target) ** 2).squeeze(1) * weight

    whole = model()
    fit(whole, inputs, targets, loss, settings, progress=False)
    cut = model()
    calls["n"] = 0
    with pytest.raises(KeyboardInterrupt):  # dies in the third epoch (19 batches + 1 validation each)
        fit(cut, inputs, targets, lambda *a: loss(*a, limit=45), settings, checkpoint=tmp_path / "c", progress=False)
    resumed = model()
    history = fit(resumed, inputs, targets, loss, settings, checkpoint=tmp_path / "c", progress=False)
    assert history["epochs_run"] == 4
    # the clock runs on across the runs: the two epochs before the cut are counted once
    assert 0 < history["resumed_seconds"] < history["seconds"]
    again = fit(model(), inputs, targets, loss, settings, checkpoint=tmp_path / "c", progress=False)
    assert again["resumed_seconds"] == again["seconds"] == history["seconds"]  # nothing left to train
    for a, b in zip(whole.state_dict().values(), resumed.state_dict().values()):
        assert torch.equal(a, b)



def test_a_fit_names_its_device_and_a_checkpoint_resumes_on_another(tmp_path):
    """FitSettings.device moves the model and its data there (the same weights as where the model
    was, on the CPU); the device is not part of what a checkpoint belongs to; a name torch does not
    know is refused."""
    torch.manual_seed(0)
    inputs, settings = torch.randn(400, 3), FitSettings(epochs=2, batch_size=100)
    targets = inputs.sum(1, keepdim=True)

    def model():
        torch.manual_seed(1)
        return torch.nn.Linear(3, 1)

    def loss(pred, target, weight):
        return ((pred - target) ** 2).squeeze(1) * weight

    here = model()
    fit(here, inputs, targets, loss, settings, checkpoint=tmp_path / "c", progress=False)
    named = model()
    again = fit(named, inputs, targets, loss, replace(settings, device="cpu"), checkpoint=tmp_path / "c",
                progress=False)
    assert again["resumed_seconds"] == again["seconds"]  # the CPU run's checkpoint, finished: nothing to train
    fresh = model()
    fit(fresh, inputs, targets, loss, replace(settings, device="cpu"), progress=False)
    for a, b in zip(here.state_dict().values(), fresh.state_dict().values()):
        assert torch.equal(a, b)
    with pytest.raises(ValueError, match="device must name a torch device"):
        FitSettings(device="gpu0")
    # the settings a certificate records: a default device left out (as before the field existed)
    assert "device" not in HamNNSettings().to_json()["fit"]
    assert HamNNSettings(fit=FitSettings(device="cpu")).to_json()["fit"]["device"] == "cpu"


def test_compute_certificate_trains_ham_nn_on_its_device(monkeypatch):
    """compute_certificate(device=...) reaches the Ham-NN fits (H_nu and u_psi) through the run's
    settings, where the settings name no device of their own."""
    import reach.training

    seen, real = [], reach.training.fit

    def spy(model, inputs, targets, loss, settings, *args, **kwargs):
        seen.append(settings.device)
        return real(model, inputs, targets, loss, settings, *args, **kwargs)

    monkeypatch.setattr(reach.training, "fit", spy)
    monkeypatch.setattr("reach.hamiltonian.neural.fit", spy)
    hs = HamNNSettings(n_states=300, n_controls=8, augment_rounds=0, hidden=(16,), control_hidden=(8,),
                       fit=FitSettings(epochs=1), control_fit=FitSettings(epochs=1))
    safe_gym.compute_certificate(gym.make("safe_gym/Bicycle-v0"), safe_gym.HamNN(hs),
                                 safe_gym.GridSolver((5, 5, 3, 5, 3)), verify=False, progress=False, device="cpu")
    assert seen == ["cpu", "cpu"]

def test_a_checkpoint_is_the_same_training_whatever_the_thread_count():
    # A sum of 8M floats differs in its last bits between one and two threads; the tag
    # must not, or a resume with another thread count is refused as another training.
    from reach.training import _tag

    x = torch.randn(1_000_000, 8, generator=torch.Generator().manual_seed(0))
    y, w = x[:, :1].clone(), torch.ones(len(x))
    settings = FitSettings(epochs=1)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = _tag(settings, x, y, w)
        torch.set_num_threads(2)
        two = _tag(settings, x, y, w)
    finally:
        torch.set_num_threads(threads)
    assert one == two
    x[123, 4] = torch.nextafter(x[123, 4], torch.tensor(10.0))  # one unit in the last place
    assert _tag(settings, x, y, w) != one


class Swerve:
    """x' = (u^2, 0): with p = (1, 0) steering hard either way is best (u = -1 and u = 1 tie)."""

    state_dim, control_dim, dt = 2, 1, 0.01

    def step(self, x, u):
        return x + self.dt * torch.cat([u ** 2, torch.zeros_like(u)], 1), self.dt


def test_a_grid_classifier_picks_one_of_two_tied_controls_where_a_regression_averages(tmp_path):
    p = torch.tensor([[1.0, 0.0]], dtype=torch.float64).expand(3000, 2)
    x = PROBLEM.state_box.sample(3000, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    d = collect(Swerve(), PROBLEM, CollectSettings(3000, 20, 0, refine_steps=0), out_dir=tmp_path / "d", states=x,
                gradients=p, progress=False)
    assert (d.u[:, 0] > 0).float().mean().item() == pytest.approx(0.5, abs=0.05)  # the labels split
    h_net, _ = train_hamiltonian(d, PROBLEM, (8,), FitSettings(epochs=1), progress=False)
    base = NeuralHamiltonian(h_net, PROBLEM.control_box)
    fit = FitSettings(epochs=15, batch_size=100, lr=3e-3)
    picked = {}
    for nodes in (0, 5):
        hs = HamNNSettings(control_hidden=(16,), control_fit=fit, control_grid=nodes)
        est, info = learn_control(base, d, PROBLEM, hs, work_dir=tmp_path / f"u{nodes}", blackbox=Swerve(),
                                  progress=False)
        assert est.h_net is h_net and info["u_samples"] == 3000
        picked[nodes] = est.optimal_control(x[:200], p[:200])[:, 0]
    assert picked[0].abs().mean() < 0.5  # the average of -1 and 1
    assert torch.equal(picked[5].abs(), torch.ones(200, dtype=torch.float64))  # a corner of the grid, one side
    assert torch.equal(control_grid(PROBLEM, 5)[:, 0], torch.linspace(-1, 1, 5, dtype=torch.float64))
    with pytest.raises(ValueError, match="black box"):
        learn_control(base, d, PROBLEM, HamNNSettings(control_grid=3), work_dir=tmp_path / "x", progress=False)
    for bad in (dict(control_grid=1), dict(control_grid=-2), dict(control_grid=2.5), dict(control_data="everywhere")):
        with pytest.raises(ValueError, match="control_"):
            HamNNSettings(**bad)


def test_u_psi_learns_at_the_value_gradients_on_a_grid(nn_certificate, tmp_path):
    """control_data="gradients": u_psi's own samples at the final value's gradients, after the solve."""
    env, _, _, hs = nn_certificate
    hs = replace(hs, augment_rounds=0, control_data="gradients", control_grid=3)
    cert = safe_gym.compute_certificate(env, safe_gym.HamNN(hs), safe_gym.GridSolver((7, 7, 5, 7, 5)),
                                        work_dir=tmp_path, progress=False)
    control = cert.provenance["ham_nn"]["control"]
    assert control["u_samples"] == 1500 and (tmp_path / "control_data" / "manifest.json").exists()
    # the grid relabels every sample, so the collection drew one control per state, unrefined
    assert Dataset.load(tmp_path / "control_data").settings["n_controls"] == 1
    grid = control_grid(cert.problem, 3).tolist()
    assert cert.learned.control_set == grid
    u = cert.safe_action(torch.tensor([[-3.0, 0.5, 2.0, 0.3, 0.1], [4.0, -2.0, -1.0, 1.0, -0.2]]))
    assert all(row in grid for row in u.tolist())


@pytest.fixture(scope="module")
def nn_certificate(tmp_path_factory):
    env = gym.make("safe_gym/Bicycle-v0", envelope="paper")
    hs = HamNNSettings(n_states=3000, n_controls=100, chunk_states=1500, hidden=(16, 16), vertices=4,
                       fit=FitSettings(epochs=2), control_hidden=(16,), control_fit=FitSettings(epochs=1),
                       augment_rounds=1, augment_states=1500)
    work = tmp_path_factory.mktemp("work")
    cert = safe_gym.compute_certificate(env, safe_gym.HamNN(hs), safe_gym.GridSolver((7, 7, 5, 7, 5)), work_dir=work,
                                        progress=False)
    return env, cert, work, hs


def test_pipeline_runs_rounds_and_resumes(nn_certificate):
    env, cert, work, hs = nn_certificate
    rounds = cert.provenance["ham_nn"]["rounds"]
    assert [r["samples"] for r in rounds] == [3000, 4500]  # the augmentation round added its states
    assert {p.name for p in work.iterdir()} >= {"data", "augment_1", "h_net_0.ckpt", "h_net_1.ckpt", "u_net.ckpt"}
    again = safe_gym.compute_certificate(env, safe_gym.HamNN(hs), safe_gym.GridSolver((7, 7, 5, 7, 5)), work_dir=work,
                                         progress=False)  # everything resumed from work_dir
    assert torch.equal(again.value_function.values, cert.value_function.values)


def test_ham_nn_certificate_round_trip(nn_certificate, tmp_path):
    env, cert, _, _ = nn_certificate
    cert.save(tmp_path / "c")
    loaded = safe_gym.Certificate.load(tmp_path / "c", env=env)
    state = [-3.0, 0.5, 2.0, 0.3, 0.1]
    assert loaded.value_at(state) == cert.value_at(state)
    assert np.array_equal(loaded.safe_action_at(state), cert.safe_action_at(state))
    assert loaded.learned is not None and loaded.candidate_controls is None
    (tmp_path / "c" / "h_net.safetensors").write_bytes(b"edited")
    with pytest.raises(ValueError, match="h_net.safetensors"):
        safe_gym.Certificate.load(tmp_path / "c", env=env)


def test_ham_ca_dataset_matches_corners(tmp_path, paper_bicycle):
    """On the bicycle, polished labels equal Ham-CA's corner maximum (control-affine)."""
    problem = safe_gym.problem_from_env(paper_bicycle)
    box = safe_gym.EnvBlackBox(paper_bicycle)
    d = collect(box, problem, CollectSettings(500, 200, 0, chunk_states=500), out_dir=tmp_path / "b", progress=False)
    corners = CornerHamiltonian(box, problem)(d.x, d.p)
    assert (corners - d.h).abs().max() < 1e-3 and (corners - d.h).abs().median() < 1e-9


@pytest.mark.parametrize("architecture", ["support", "mlp"])
def test_margin_lowers_h_by_margin_times_norm(tmp_path, architecture):
    d = small(tmp_path, n_states=200)
    net, _ = train_hamiltonian(d, PROBLEM, (16,), FitSettings(epochs=1), architecture=architecture, progress=False)
    plain = NeuralHamiltonian(net, PROBLEM.control_box)
    shifted = NeuralHamiltonian(net, PROBLEM.control_box, margin=0.25)
    x, p = d.x[:40], torch.randn(40, 2, dtype=torch.float64)
    assert torch.allclose(shifted(x, p), plain(x, p) - 0.25 * torch.linalg.vector_norm(p, dim=1), atol=1e-12)
    assert torch.allclose(shifted.dissipation(x), plain.dissipation(x) + 0.25)
    frozen = shifted.frozen(x, (4, 10))
    h = frozen.hamiltonian([q.reshape(4, 10) for q in p.t()]).reshape(-1)
    assert torch.allclose(h, shifted(x, p), atol=1e-5)
    alpha = torch.stack([torch.as_tensor(a).expand(4, 10).reshape(-1) for a in frozen.dissipation()], 1)
    assert torch.allclose(alpha, shifted.dissipation(x), atol=1e-5)
    shifted.save(tmp_path)
    assert NeuralHamiltonian.load(tmp_path).margin == 0.25
    with pytest.raises(ValueError, match="margin"):
        NeuralHamiltonian(net, PROBLEM.control_box, margin=-1.0)


@pytest.mark.parametrize("architecture", ["support", "mlp"])
def test_margin_per_coordinate_lowers_h_by_a_weighted_l1_norm(tmp_path, architecture):
    d = small(tmp_path, n_states=200)
    net, _ = train_hamiltonian(d, PROBLEM, (16,), FitSettings(epochs=1), architecture=architecture, progress=False)
    plain = NeuralHamiltonian(net, PROBLEM.control_box)
    shifted = NeuralHamiltonian(net, PROBLEM.control_box, margin=[0.25, 0.05])
    x, p = d.x[:40], torch.randn(40, 2, dtype=torch.float64)
    expected = plain(x, p) - 0.25 * p[:, 0].abs() - 0.05 * p[:, 1].abs()
    assert torch.allclose(shifted(x, p), expected, atol=1e-12)
    assert torch.allclose(shifted.dissipation(x), plain.dissipation(x) + torch.tensor([0.25, 0.05]).double())
    frozen = shifted.frozen(x, (4, 10))
    h = frozen.hamiltonian([q.reshape(4, 10) for q in p.t()]).reshape(-1)
    assert torch.allclose(h, expected, atol=1e-5)
    alpha = torch.stack([torch.as_tensor(a).expand(4, 10).reshape(-1) for a in frozen.dissipation()], 1)
    assert torch.allclose(alpha, shifted.dissipation(x), atol=1e-5)
    shifted.save(tmp_path)
    assert NeuralHamiltonian.load(tmp_path).margin == [0.25, 0.05]
    for bad in ([0.1], [0.1, -0.1], [0.1, float("nan")]):
        with pytest.raises(ValueError, match="per coordinate"):
            NeuralHamiltonian(net, PROBLEM.control_box, margin=bad)


def test_margin_weights_recover_a_linear_quantile():
    """Residuals (|p| . c) U with U ~ U[0, 1]: the q-quantile given |p| is (|p| . q c) exactly."""
    gen = torch.Generator().manual_seed(0)
    p_abs = torch.rand(40_000, 3, generator=gen, dtype=torch.float64)
    c = torch.tensor([0.02, 0.005, 0.0], dtype=torch.float64)
    residuals = (p_abs @ c) * torch.rand(40_000, generator=gen, dtype=torch.float64)
    weights = torch.tensor(margin_weights(residuals, p_abs, quantile=0.95), dtype=torch.float64)
    assert torch.allclose(weights, 0.95 * c, atol=1e-3)
    covered = float((residuals <= p_abs @ weights).double().mean())
    assert abs(covered - 0.95) < 0.01
    with pytest.raises(ValueError, match="quantile"):
        margin_weights(residuals, p_abs, quantile=1.0)
    with pytest.raises(ValueError, match="share N"):
        margin_weights(residuals[:5], p_abs)


def test_calibrated_margin_covers_the_held_out_overestimates(tmp_path):
    d = small(tmp_path, n_states=4000, chunk_states=1000)
    fit = FitSettings(epochs=3, val_fraction=0.1)
    hs = HamNNSettings(hidden=(16,), fit=fit, calibrated_margin=1.0, margin_quantile=0.9)
    estimator, info = learn_hamiltonian(d, PROBLEM, hs, work_dir=tmp_path, tag="t", with_control=False,
                                        progress=False)
    assert isinstance(estimator.margin, list) and len(estimator.margin) == 2 and info["margin"] == estimator.margin
    assert min(estimator.margin) >= 0 and max(estimator.margin) > 0
    held_out, _ = validation_split(len(d), fit)
    covered = (estimator(d.x[held_out], d.p[held_out]) <= d.h[held_out] + 1e-9).double().mean()
    assert 0.8 <= float(covered) <= 0.97
    with pytest.raises(ValueError, match="not both"):
        HamNNSettings(margin=0.01, calibrated_margin=1.0)


def test_labels_from_recorded_flows_of_a_finite_control_set():
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(50, 2, generator=gen, dtype=torch.float64)
    controls = torch.tensor([[-1.0], [0.0], [1.0]], dtype=torch.float64)
    flows = torch.stack([torch.stack([x[:, 1], c.expand(50)], 1) for c in controls[:, 0]], 1)  # double integrator
    d = label_transitions(x, flows, controls, costates=4, seed=2)
    assert len(d) == 200 and torch.equal(d.x[:4], x[:1].expand(4, 2))
    assert torch.allclose(torch.linalg.vector_norm(d.p, dim=1), torch.ones(200, dtype=torch.float64))
    assert torch.allclose(d.h, exact_h(d.x, d.p)) and torch.equal(d.u[:, 0], torch.sign(d.p[:, 1]))
    again = label_transitions(x, flows, controls, costates=4, seed=2)
    assert torch.equal(again.p, d.p)
    with pytest.raises(ValueError, match="flows"):
        label_transitions(x, flows[:, :2], controls)


def test_a_classifier_u_psi_picks_from_a_finite_control_set(tmp_path):
    gen = torch.Generator().manual_seed(1)
    x = 2 * torch.rand(2000, 2, generator=gen, dtype=torch.float64) - 1
    controls = torch.tensor([[-1.0], [0.0], [1.0]], dtype=torch.float64)
    flows = torch.stack([torch.stack([x[:, 1], c.expand(2000)], 1) for c in controls[:, 0]], 1)
    d = label_transitions(x, flows, controls, seed=0)
    net, _ = train_control(d, PROBLEM, (32,), FitSettings(epochs=10, batch_size=100), control_set=controls,
                           progress=False)
    h_net, _ = train_hamiltonian(d, PROBLEM, (16,), FitSettings(epochs=1), progress=False)
    est = NeuralHamiltonian(h_net, PROBLEM.control_box, net, control_set=controls.tolist())
    u = est.optimal_control(d.x[:500], d.p[:500])
    assert set(u[:, 0].tolist()) <= {-1.0, 0.0, 1.0}
    assert float((u[:, 0] == torch.sign(d.p[:500, 1])).double().mean()) > 0.9  # u* = sign(p_2)
    est.save(tmp_path)
    assert torch.equal(NeuralHamiltonian.load(tmp_path).optimal_control(d.x[:50], d.p[:50]), u[:50])
    with pytest.raises(ValueError, match="control_set"):
        train_control(d, PROBLEM, control_set=[[0.5]], progress=False)


def test_ham_nn_learns_on_the_widened_box_deepreach_trains_on(tmp_path):
    """H_nu and u_psi must hold where the solver asks them: on DeepReach's widened box."""
    from reach.deepreach import DeepReachSettings

    env = gym.make("safe_gym/Bicycle-v0", envelope="paper")
    hs = HamNNSettings(n_states=1000, n_controls=20, chunk_states=1000, hidden=(8,), vertices=4,
                       fit=FitSettings(epochs=1), control_hidden=(8,), control_fit=FitSettings(epochs=1),
                       augment_rounds=0, control_data="gradients", control_grid=3)
    dr = DeepReachSettings(width=16, hidden_layers=1, numpoints=200, pretrain_iters=2, counter_end=5, iterations=8,
                           widen=(1.0, 1.0, 0.0, 0.0, 0.0))
    cert = safe_gym.compute_certificate(env, safe_gym.HamNN(hs), safe_gym.DeepReachSolver(dr), work_dir=tmp_path,
                                        progress=False)
    high = env.unwrapped.state_high
    assert cert.problem.state_box.high[0] == high[0] and float(cert.value_function.high[0]) == high[0] + 1.0
    for part in ("data", "control_data"):
        x = Dataset.load(tmp_path / part).x
        assert float(x[:, 0].max()) > high[0] + 0.5 and float(x[:, 2].max()) <= high[2]


def test_u_psi_from_transitions_learns_the_recorded_maximiser_at_the_values_gradients(tmp_path):
    """Visited states, three recorded flows each, a value whose gradient is (1, 1) everywhere:
    <p, f_k> is c_k + x_0 d_k over sqrt 2, so the maximiser changes with x_0 (k = 2 below 0.5,
    k = 0 above)."""
    from reach.ham_nn import GradientLabels, control_from_transitions

    class Linear:
        def grad(self, x, t=0.0):
            return torch.ones_like(x)

    x = 2 * torch.rand(4000, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64) - 1
    c, d = torch.tensor([0.0, 0.5, 1.0], dtype=torch.float64), torch.tensor([1.0, 0.0, -1.0], dtype=torch.float64)
    flows = torch.zeros(4000, 3, 2, dtype=torch.float64)
    flows[:, :, 0] = c + x[:, :1] * d
    controls = torch.tensor([[-1.0], [0.0], [1.0]], dtype=torch.float64)
    transitions = {"x": x, "flows": flows, "controls": controls, "corners": [0, 2]}
    h_net, _ = train_hamiltonian(label_transitions(x, flows, controls), PROBLEM, (8,),
                                 FitSettings(epochs=1, batch_size=256), architecture="support", vertices=3,
                                 progress=False)
    base = NeuralHamiltonian(h_net, PROBLEM.control_box, control_set=controls.tolist())
    hs = HamNNSettings(control_hidden=(32, 32), control_fit=FitSettings(epochs=40, batch_size=256, patience=40))
    est, info = control_from_transitions(base, transitions, PROBLEM, Linear(), hs, GradientLabels(times=(0.0, 0.5)),
                                         work_dir=tmp_path, progress=False)
    assert info["u_samples"] == 8000 and info["u_times"] == [0.0, 0.5]
    probe = torch.tensor([[-0.8, 0.0], [0.0, 0.3], [0.9, -0.5]], dtype=torch.float64)
    u = est.optimal_control(probe, torch.ones_like(probe))
    assert u[:, 0].tolist() == [1.0, 1.0, -1.0]  # k = 2 (u = 1) below x_0 = 0.5, k = 0 (u = -1) above
    # ignoring x_0's component, the labels see <p, f_k> = 0 for every k: no direction, no sample
    flows[:, :, 1] = torch.tensor([0.0, 1.0, 2.0], dtype=torch.float64)  # now coordinate 1 picks k = 2
    est, info = control_from_transitions(base, transitions, PROBLEM, Linear(), hs, GradientLabels(ignore=(0,)),
                                         work_dir=tmp_path / "ignore", progress=False)
    assert info["u_ignored"] == [0]
    assert est.optimal_control(probe, torch.ones_like(probe))[:, 0].tolist() == [1.0, 1.0, 1.0]
    for bad in ((2,), (-1,), (0.5,)):
        with pytest.raises(ValueError, match="ignore must hold"):
            control_from_transitions(base, transitions, PROBLEM, Linear(), hs, GradientLabels(ignore=bad),
                                     work_dir=tmp_path)
    with pytest.raises(ValueError, match="no direction"):
        control_from_transitions(base, transitions, PROBLEM, Linear(), hs, GradientLabels(ignore=(0, 1)),
                                 work_dir=tmp_path)
    with pytest.raises(TypeError, match="GradientLabels"):
        control_from_transitions(base, transitions, PROBLEM, Linear(), hs, (0.0,), work_dir=tmp_path)


def test_the_older_import_path_still_works():
    from reach.ham_nn import HamNNSettings
    from safe_gym.ham_nn import HamNNSettings as older

    assert older is HamNNSettings
