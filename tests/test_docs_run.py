"""Every Python block of the README and docs/ runs: page by page, its blocks in order in one
namespace, in a fresh folder, at a small size. ``SMALL`` lists, per page, the only edits made to
its text before it runs (sizes: samples, iterations, steps, grids); each must be found in the
page, so a page that changes under them fails here rather than running at full size.

The bicycle's default certificate (``compute_certificate(env)``, verified or with
``verify=False``) is computed once for the session and handed to every page that asks for it
(a copy bound to the page's env; conftest's ``shared_default``): the README's quickstart, which
runs first and as written, makes that call itself and is checked for what it shows."""

import re
import sys
from pathlib import Path

import gymnasium as gym
import pytest

ROOT = Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"^```python\n(.*?)^```", re.M | re.S)
# Verification's smallest sizes: 0 violations certify epsilon only from zero_violation_samples
# (23,015 at the default 1e-3 and beta 1e-10; 219 at 0.1): a page's run at a small size certifies 0.1.
FEW = "n_samples=300, epsilons=(0.1,)"
# the pendulum: a coarser grid, and FEW rollouts where verify=True takes VerifySettings' 30,000
PENDULUM = ("GridSolver((61, 61)), verify=True)", f"GridSolver((21, 21)), verify=safe_gym.VerifySettings({FEW}))")

# page -> [(text, its small-size replacement)]
SMALL = {
    "README.md": [("learn(100_000", "learn(512"), ("episodes=100)", "episodes=3)"),
                  PENDULUM],
    "certificates.md": [],
    "envs.md": [PENDULUM,
                ("cert.safe_states(100)", "cert.safe_states(3)"), ("episodes=100)", "episodes=3)")],
    "method.md": [("n_states=500_000, n_controls=10_000", "n_states=1_000, n_controls=50"),
                  ("HamNNSettings(n_states=500_000, augment_rounds=1)",
                   "HamNNSettings(n_states=500, n_controls=20, augment_rounds=1)"),
                  ('GridSolver((21, 21, 11, 21, 7)), work_dir="bicycle-ham-nn")',
                   f'GridSolver((5, 5, 3, 5, 3)), work_dir="bicycle-ham-nn", verify=safe_gym.VerifySettings({FEW}))'),
                  ("numpoints=5000, iterations=20_000", "numpoints=200, iterations=20"),
                  ('checkpoint="car.ckpt"))', f'checkpoint="car.ckpt"), verify=safe_gym.VerifySettings({FEW}))'),
                  ("numpoints=2000, iterations=5000", "numpoints=100, iterations=5"),
                  ("n_states=100_000, n_controls=1_000", "n_states=500, n_controls=20"),
                  ("compare(env, TABLE_I,", "compare(env, TABLE_I[:4],"),  # MB's 5 nets on 200k: test_ensemble
                  ("n_samples=30_000", FEW), ("shape=(31, 31, 21, 51, 11)", "shape=(7, 7, 5, 9, 5)")],
    "parallel.md": [("n_samples=30_000", FEW)] * 2,
    "quadruped.md": [('gym.make("safe_gym/Quadruped-v0")  ',  # how much walking Ham-NN learns from
                      'gym.make("safe_gym/Quadruped-v0", visits={"n_chunks": 2, "runs_per_chunk": 1, '
                      '"steps_per_run": 30})  '),
                     ("iterations=8000", "iterations=5"), ("numpoints=5000", "numpoints=100"),
                     ("n_samples=40_000, guard=10", "n_samples=50, epsilons=(0.5,), guard=10")],
    "training.md": [("learn(100_000", "learn(512")],
    "verification.md": [("n_samples=300_000, epsilons=(1e-2, 1e-3)", "n_samples=300, epsilons=(0.1, 0.2)")],
}
SAVED_BEFORE = {"training.md": "bicycle.cert"}  # the README's quickstart saves it; the page loads it
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def small_page(page: Path) -> list[str]:
    text = page.read_text()
    for old, new in SMALL.get(page.name, []):
        assert old in text, f"{page.name} no longer says {old!r}: update tests/test_docs_run.py's SMALL"
        text = text.replace(old, new, 1)
    return BLOCK.findall(text)


def shows_the_filter(scope: dict, folder: Path) -> None:
    """The README's quickstart (its first block, run as written) shows what the README says it
    shows: failures unfiltered, none filtered, goals kept; the certificate saved."""
    unfiltered, filtered = scope["result"].rows
    assert filtered.failures == 0 < unfiltered.failures
    assert filtered.goal_rate >= unfiltered.goal_rate
    assert (folder / "bicycle.cert" / "manifest.json").exists()


CHECKS = {("README.md", 0): shows_the_filter}  # (page, block) -> what its run must show


@pytest.mark.parametrize("page", [p for p in PAGES if BLOCK.search(p.read_text())], ids=lambda p: p.name)
def test_every_python_block_runs(page, shared_default, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    if page.name in SAVED_BEFORE:
        shared_default(gym.make("safe_gym/Bicycle-v0")).save(SAVED_BEFORE[page.name])
    monkeypatch.setenv("RAY_ADDRESS", "")  # a page's Ray(workers=2) starts its own local cluster
    scope: dict = {}
    try:
        for i, code in enumerate(small_page(page)):
            exec(compile(code, f"{page.name} block {i}", "exec"), scope)  # noqa: S102 - the page's own code
            if (page.name, i) in CHECKS:
                CHECKS[page.name, i](scope, tmp_path)
    finally:
        ray = sys.modules.get("ray")
        if ray is not None and ray.is_initialized():  # the cluster a page started is not the next test's
            ray.shutdown()


def test_small_sizes_edit_only_the_pages_they_name():
    assert set(SMALL) <= {p.name for p in PAGES}
    unlisted = [p.name for p in PAGES if BLOCK.search(p.read_text()) and p.name not in SMALL]
    assert not unlisted, f"pages with Python blocks but no SMALL entry: {unlisted}"
    assert gym.spec("safe_gym/Bicycle-v0").kwargs == {}  # what the shared default call recognises
