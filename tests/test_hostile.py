"""Bad input at every public entry point: NaN, infinities, wrong shapes and types, values out
of range, missing and damaged files. Each is refused at once with an error that names the
argument (or, for the CLI, one line and exit status 2), and nothing is lost."""

import json
import math
import shutil

import gymnasium as gym
import numpy as np
import pytest

import safe_gym
from safe_gym import Certificate, SafetyFilterWrapper
from safe_gym.cli import main
from safe_gym.filters import (
    CertificateAction,
    InterventionPenalty,
    Lookahead,
    NearestAdmissible,
    PreferredHold,
    ValueCheck,
)

SAFE = [-4.5, 4.5, 0.5, 0.0, 0.0]
NAN, INF = math.nan, math.inf


def bike():
    return gym.make("safe_gym/Bicycle-v0")


@pytest.fixture(scope="module")
def saved(small_certificate, tmp_path_factory):
    return small_certificate.save(tmp_path_factory.mktemp("hostile") / "bike.cert")


# -- the filter and its rules ---------------------------------------------------------------

FILTER_CASES = {
    "threshold-nan": (dict(threshold=NAN), ValueError, "threshold"),
    "threshold-inf": (dict(threshold=INF), ValueError, "threshold"),
    "threshold-minus-inf": (dict(threshold=-INF), ValueError, "threshold"),
    "threshold-text": (dict(threshold="0.1"), TypeError, "threshold"),
    "threshold-bool": (dict(threshold=True), TypeError, "threshold"),
    "outside-unknown": (dict(outside="sometimes"), ValueError, "outside"),
    "outside-wrong-count": (dict(outside=["pass", "clip"]), ValueError, "one per state dimension"),
    "candidates-nan": (dict(intervene=NearestAdmissible(candidates=[[NAN, 0.0]])), ValueError, "candidates"),
    "candidates-shape": (dict(intervene=NearestAdmissible(candidates=[[0.0, 0.0, 0.0]])), ValueError, "candidates"),
    "value-check-with-nearest": (dict(admit=ValueCheck(), intervene=NearestAdmissible()), ValueError, "Lookahead"),
}


@pytest.mark.parametrize("kwargs, error, match", FILTER_CASES.values(), ids=FILTER_CASES.keys())
def test_the_filter_refuses_bad_arguments(small_certificate, kwargs, error, match):
    with pytest.raises(error, match=match):
        SafetyFilterWrapper(bike(), small_certificate, **kwargs)


@pytest.mark.parametrize("certificate", [None, "bike.cert", 0.5], ids=["none", "path", "number"])
def test_the_filter_refuses_what_is_not_a_certificate(certificate):
    with pytest.raises(TypeError, match="safe_gym.Certificate"):
        SafetyFilterWrapper(bike(), certificate)


RULE_CASES = {
    "margin-nan": (lambda: ValueCheck(margin=NAN), ValueError, "margin"),
    "margin-negative": (lambda: ValueCheck(margin=-0.1), ValueError, "margin"),
    "margin-text": (lambda: Lookahead(margin="0.1"), TypeError, "margin"),
    "depth-zero": (lambda: Lookahead(depth=0), ValueError, "depth"),
    "depth-fraction": (lambda: Lookahead(depth=2.5), ValueError, "depth"),
    "depth-text": (lambda: Lookahead(depth="2"), TypeError, "depth"),
    "per-axis-one": (lambda: NearestAdmissible(per_axis=1), ValueError, "per_axis"),
    "refine-negative": (lambda: NearestAdmissible(refine=-1), ValueError, "refine"),
    "guard-negative": (lambda: CertificateAction(guard=-1), ValueError, "guard"),
    "floor-inf": (lambda: PreferredHold("reward", reentry=2, floor=INF), ValueError, "floor"),
    "prefer-unknown": (lambda: PreferredHold("nearest"), ValueError, "prefer"),
    "penalty-nan": (lambda: InterventionPenalty(bike(), NAN), ValueError, "penalty"),
    "penalty-negative": (lambda: InterventionPenalty(bike(), -0.1), ValueError, "penalty"),
}


@pytest.mark.parametrize("make, error, match", RULE_CASES.values(), ids=RULE_CASES.keys())
def test_rules_refuse_bad_numbers(make, error, match):
    with pytest.raises(error, match=match):
        make()


STEP_CASES = {"nan": [NAN, 0.0], "inf": [0.0, INF], "shape": [0.0, 0.0, 0.0], "outside-space": [100.0, 0.0]}


@pytest.mark.parametrize("action", STEP_CASES.values(), ids=STEP_CASES.keys())
def test_a_step_refuses_bad_actions(small_certificate, action):
    env = SafetyFilterWrapper(bike(), small_certificate)
    env.reset(options={"state": SAFE})
    with pytest.raises(ValueError, match="action"):
        env.step(np.array(action))


@pytest.mark.parametrize("state", [[NAN, 0, 1, 0, 0], [0, 0, 1], [0, 0, INF, 0, 0]], ids=["nan", "short", "inf"])
def test_a_reset_refuses_bad_states(small_certificate, state):
    env = SafetyFilterWrapper(bike(), small_certificate)
    with pytest.raises(ValueError, match="state"):
        env.reset(options={"state": state})


def test_a_threshold_below_the_verified_one_warns(small_certificate):
    assert small_certificate.epsilon is not None  # verified where cheap: the bicycle is
    with pytest.warns(UserWarning, match="below the certificate's verified delta"):
        SafetyFilterWrapper(bike(), small_certificate, threshold=small_certificate.threshold - 0.1)


# -- computing, verifying, evaluating -------------------------------------------------------

COMPUTE_CASES = {
    "env-as-id": (dict(env="safe_gym/Bicycle-v0"), TypeError, r"gym.make\('safe_gym/Bicycle-v0'\)"),
    "env-none": (dict(env=None), TypeError, "gymnasium.Env"),
    "horizon-nan": (dict(horizon=NAN), ValueError, "horizon"),
    "horizon-negative": (dict(horizon=-1.0), ValueError, "horizon"),
    "method-unknown": (dict(method="ham-xx"), ValueError, "unknown method"),
    "solver-unknown": (dict(solver="magic"), ValueError, "unknown solver"),
    "seed-negative": (dict(seed=-1), ValueError, "seed"),
    "verify-text": (dict(verify="yes"), ValueError, "verify"),
}


GRID_CASES = {
    "grid-fraction": ((7.5, 7, 5, 7, 5), ValueError, r"grid_shape\[0\]"),
    "grid-two-nodes": ((2, 7, 5, 7, 5), ValueError, r"grid_shape\[0\]"),
    "grid-rank": ((7, 7), ValueError, "2 axes for a 5-D state"),
    "grid-text": ("77575", TypeError, "grid_shape"),
    "grid-beyond-memory": ((100_000, 100_000, 5, 7, 5), ValueError, "GiB, this machine has"),
}


@pytest.mark.parametrize("shape, error, match", GRID_CASES.values(), ids=GRID_CASES.keys())
def test_a_bad_grid_is_refused_before_any_work(shape, error, match):
    with pytest.raises(error, match=match):
        safe_gym.compute_certificate(bike(), solver=safe_gym.GridSolver(shape), progress=False)


@pytest.mark.parametrize("kwargs, error, match", COMPUTE_CASES.values(), ids=COMPUTE_CASES.keys())
def test_compute_certificate_refuses_before_any_work(kwargs, error, match):
    kwargs = {"env": bike(), "progress": False, **kwargs}
    with pytest.raises(error, match=match):
        safe_gym.compute_certificate(kwargs.pop("env"), **kwargs)


VERIFY_CASES = {
    "samples-zero": (dict(n_samples=0), ValueError, "n_samples"),
    "epsilon-zero": (dict(epsilons=(0.0,)), ValueError, r"epsilons\[0\]"),
    "epsilon-nan": (dict(epsilons=(NAN,)), ValueError, r"epsilons\[0\]"),
    "epsilon-scalar": (dict(epsilons=1e-3), ValueError, "sequence"),
    "beta-above-one": (dict(beta=1.5), ValueError, "beta"),
    "rule-unknown": (dict(rule="both"), ValueError, "rule"),
    "guard-fraction": (dict(guard=0.5), ValueError, "guard"),
}


@pytest.mark.parametrize("kwargs, error, match", VERIFY_CASES.values(), ids=VERIFY_CASES.keys())
def test_verify_refuses_before_any_rollout(saved, kwargs, error, match):
    cert = Certificate.load(saved, env=bike())
    before = cert.threshold
    with pytest.raises(error, match=match):
        safe_gym.verify(cert, bike(), safe_gym.VerifySettings(**{"n_samples": 100, **kwargs}), progress=False)
    assert cert.threshold == before  # nothing changed


def test_verify_refuses_what_is_not_a_certificate():
    with pytest.raises(TypeError, match="cert must be"):
        safe_gym.verify(None, bike(), safe_gym.VerifySettings(100))


EVALUATE_CASES = {
    "episodes-zero": (dict(episodes=0), ValueError, "episodes"),
    "episodes-fraction": (dict(episodes=2.5), ValueError, "episodes"),
    "max-steps-zero": (dict(max_steps=0), ValueError, "max_steps"),
    "certificate-path": (dict(certificate="bike.cert"), TypeError, "certificate"),
    "agent-unknown": (dict(agent="clever"), ValueError, "unknown agent"),
}


@pytest.mark.parametrize("kwargs, error, match", EVALUATE_CASES.values(), ids=EVALUATE_CASES.keys())
def test_evaluate_refuses_bad_arguments(kwargs, error, match):
    kwargs = {"agent": "random", "episodes": 1, **kwargs}
    with pytest.raises(error, match=match):
        safe_gym.evaluate(bike(), kwargs.pop("agent"), **kwargs)


# -- files ----------------------------------------------------------------------------------

def damaged(saved, tmp_path, how):
    copy = tmp_path / "copy.cert"
    shutil.copytree(saved, copy)
    value = copy / "value.safetensors"
    if how == "truncated":
        value.write_bytes(value.read_bytes()[:100])
    elif how == "bit-flip":
        data = bytearray(value.read_bytes())
        data[len(data) // 2] ^= 0x10
        value.write_bytes(bytes(data))
    elif how == "pickle":
        import pickle

        value.write_bytes(pickle.dumps({"never": "unpickled"}))
    elif how == "manifest-garbage":
        (copy / "manifest.json").write_text("{not json")
    elif how == "manifest-edited":
        manifest = json.loads((copy / "manifest.json").read_text())
        manifest["threshold"] = -10.0  # without recomputing the hash
        (copy / "manifest.json").write_text(json.dumps(manifest))
    elif how == "value-missing":
        value.unlink()
    return copy


@pytest.mark.parametrize("how, match", [
    ("truncated", "SHA-256 does not match"), ("bit-flip", "SHA-256 does not match"),
    ("pickle", "SHA-256 does not match"), ("manifest-garbage", "not a certificate directory"),
    ("manifest-edited", "edited or damaged"), ("value-missing", "missing"),
])
def test_damaged_files_are_refused(saved, tmp_path, how, match):
    with pytest.raises(ValueError, match=match):
        Certificate.load(damaged(saved, tmp_path, how))


def test_a_missing_or_foreign_certificate_is_refused(saved, tmp_path):
    with pytest.raises(FileNotFoundError, match="no certificate"):
        Certificate.load(tmp_path / "nowhere.cert")
    with pytest.raises(ValueError, match="another problem"):
        Certificate.load(saved, env=gym.make("safe_gym/SlipCar-v0"))


# -- the command line -----------------------------------------------------------------------

def one_line_error(capsys, argv, command):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"safe-gym {command}: error: "), err
    return err


def cli_cases(saved, tmp_path):
    notes = tmp_path / "notes"
    notes.mkdir(exist_ok=True)
    (notes / "todo.txt").write_text("mine")
    cert = str(saved)
    return {
        "unknown-env": (["certify", "bicycel", "-o", str(tmp_path / "x")], "known here: bicycle"),
        "env-kwargs-json": (["certify", "bicycle", "--env-kwargs", "{oops", "-o", str(tmp_path / "x")], "JSON"),
        "env-kwargs-keyword": (["certify", "bicycle", "--env-kwargs", '{"wheels": 3}', "-o", str(tmp_path / "x")],
                               "does not take --env-kwargs"),
        "grid-rank": (["certify", "bicycle", "--grid", "7", "7", "-o", str(tmp_path / "x")], "2 axes"),
        "output-not-a-certificate": (["certify", "bicycle", "-o", str(notes)], "not a certificate"),
        "output-under-a-file": (["certify", "bicycle", "-o", str(notes / "todo.txt" / "c")], "is a file"),
        "output-exists": (["certify", "bicycle", "-o", cert], "--overwrite"),
        "missing-certificate": (["evaluate", "bicycle", "--certificate", str(tmp_path / "none")], "no certificate"),
        "another-envs-certificate": (["evaluate", "slipcar", "--certificate", cert], "another problem"),
        "missing-agent": (["evaluate", "bicycle", "--certificate", cert, "--agent", "nomodel.zip"], "no file"),
        "damaged-certificate": (["evaluate", "bicycle", "--certificate", str(damaged(saved, tmp_path, "truncated"))],
                                "SHA-256"),
        "verify-over-notes": (["verify", "bicycle", "--certificate", cert, "-o", str(notes)], "not a certificate"),
    }


CLI_IDS = ["unknown-env", "env-kwargs-json", "env-kwargs-keyword", "grid-rank", "output-not-a-certificate",
           "output-under-a-file", "output-exists", "missing-certificate", "another-envs-certificate",
           "missing-agent", "damaged-certificate", "verify-over-notes"]


@pytest.mark.parametrize("case", CLI_IDS)
def test_the_cli_says_what_is_wrong_in_one_line(saved, tmp_path, capsys, case):
    argv, match = cli_cases(saved, tmp_path)[case]
    command = argv[0]
    assert match in one_line_error(capsys, argv, command)
    assert (tmp_path / "notes" / "todo.txt").read_text() == "mine" and not (tmp_path / "x").exists()


@pytest.mark.parametrize("argv", [
    ["evaluate", "bicycle", "--certificate", "c", "--episodes", "0"],
    ["evaluate", "bicycle", "--certificate", "c", "--threshold", "nan"],
    ["verify", "bicycle", "--certificate", "c", "--epsilon", "1.5"],
    ["verify", "bicycle", "--certificate", "c", "--samples", "many"],
    ["certify", "bicycle", "--horizon", "-inf", "-o", "x"],
], ids=["episodes-zero", "threshold-nan", "epsilon-above-one", "samples-text", "horizon-inf"])
def test_the_cli_refuses_bad_values_as_it_parses(capsys, argv):
    with pytest.raises(SystemExit) as done:
        main(argv)
    assert done.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"safe-gym {argv[0]}: error: argument"), err


def test_debug_shows_the_traceback_and_version_prints(capsys):
    from safe_gym.cli import UsageError

    with pytest.raises(UsageError, match="no certificate"):
        main(["evaluate", "bicycle", "--certificate", "/nowhere/c.cert", "--debug"])
    with pytest.raises(SystemExit) as done:
        main(["--version"])
    assert done.value.code == 0 and capsys.readouterr().out.startswith(f"safe-gym {safe_gym.__version__}")


def test_every_option_has_help_and_shows_its_default():
    from safe_gym.cli import build_parser

    parser = build_parser()
    commands = next(a for a in parser._actions if a.dest == "command").choices
    for name, sub in commands.items():
        text = sub.format_help()
        for action in sub._actions:
            assert action.help, f"{name} {action.option_strings or action.dest} has no help"
            shown = action.default is not None and not isinstance(action.default, bool)  # 0 is shown, False not
            if action.option_strings and shown and action.default != "==SUPPRESS==":
                assert "default" in (action.help or "") or f"(default: {action.default}" in " ".join(
                    text.split()), f"{name} {action.option_strings} hides its default {action.default!r}"


# -- what a new user's try found (nothing of theirs lost, nothing written that load refuses) --

def test_too_few_samples_are_refused_before_any_rollout(saved, capsys):
    cert = Certificate.load(saved, env=bike())
    before = (cert.threshold, cert.epsilon)
    with pytest.raises(ValueError, match="cannot certify epsilon=0.01 at beta=1e-10"):
        safe_gym.verify(cert, bike(), safe_gym.VerifySettings(1000), progress=False)
    assert (cert.threshold, cert.epsilon) == before
    assert "even 0 violations need 2,292 samples" in one_line_error(
        capsys, ["verify", "bicycle", "--certificate", str(saved), "--samples", "1000"], "verify")
    assert Certificate.load(saved).threshold == before[0]  # the input untouched


def test_a_certificate_load_would_refuse_is_never_written(small_certificate, tmp_path):
    import copy

    bad = copy.copy(small_certificate)
    bad.threshold = math.inf
    with pytest.raises(ValueError, match="threshold must be a finite number"):
        bad.save(tmp_path / "inf.cert")
    with pytest.raises(TypeError, match="overwrite must be True or False"):
        small_certificate.save(tmp_path / "c.cert", overwrite="no")
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "empty").mkdir()  # an empty folder holds nothing to lose
    assert Certificate.load(small_certificate.save(tmp_path / "empty")).threshold == small_certificate.threshold


@pytest.mark.parametrize("command", ["verify", "certify"])
def test_a_checkpoint_path_holding_the_users_file_is_refused_and_kept(saved, tmp_path, capsys, command):
    notes = tmp_path / "notes.txt"
    notes.write_text("my important notes")
    sibling = tmp_path / "r.st.tmp"
    sibling.write_text("mine too")
    tail = ["--samples", "3000", "--epsilon", "0.01", "-o", str(tmp_path / "v.cert")] if command == "verify" else \
        ["--grid", "5", "5", "5", "5", "5", "--no-verify", "-o", str(tmp_path / "v.cert")]
    head = [command, "bicycle"] + (["--certificate", str(saved)] if command == "verify" else [])
    assert "not a" in one_line_error(capsys, head + ["--checkpoint", str(notes)] + tail, command)
    assert notes.read_text() == "my important notes"
    assert "is a folder" in one_line_error(capsys, head + ["--checkpoint", str(tmp_path)] + tail, command)
    assert main(head + ["--checkpoint", str(tmp_path / "r.st")] + tail) == 0  # a new file: written
    assert sibling.read_text() == "mine too" and (tmp_path / "r.st").is_file()


def test_the_demo_refuses_a_folder_of_the_users_before_any_work(tmp_path, capsys):
    mine = tmp_path / "dd"
    mine.mkdir()
    (mine / "report.md").write_text("MY REPORT")
    assert "nothing of yours is overwritten" in one_line_error(capsys, ["demo", "-o", str(mine)], "demo")
    assert (mine / "report.md").read_text() == "MY REPORT"


def test_the_cli_prints_warnings_in_one_line_and_takes_debug_anywhere(saved, capsys):
    table = ["evaluate", "bicycle", "--certificate", str(saved), "--episodes", "1", "--format", "json",
             "--threshold=-5"]
    assert main(table) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [e for e in err if e.startswith("safe-gym evaluate: warning: ")] and err
    from safe_gym.cli import UsageError

    with pytest.raises(UsageError):
        main(["--debug", "evaluate", "bicycle", "--certificate", "/nowhere/c.cert"])


def test_a_manifest_without_a_problem_table_says_so(saved, tmp_path):
    from safe_gym.certificate_files import manifest_hash

    copy = tmp_path / "c.cert"
    shutil.copytree(saved, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["problem"] = None
    manifest["manifest_sha256"] = manifest_hash(manifest)
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="problem must be a table"):
        Certificate.load(copy)


def test_what_a_review_found_is_one_line_or_accepted(small_certificate, tmp_path, capsys):
    import torch

    notes = tmp_path / "notes.txt"
    notes.write_text("mine")
    argv = ["certify", "bicycle", "--solver", "deepreach", "--iterations", "2", "--width", "8", "--points", "16",
            "--no-verify", "--checkpoint", str(notes), "-o", str(tmp_path / "x")]
    assert "not a training checkpoint" in one_line_error(capsys, argv, "certify") and notes.read_text() == "mine"
    assert "No module named" in one_line_error(capsys, ["certify", "nosuchmodule:Env-v0", "-o",
                                                        str(tmp_path / "y")], "certify")
    for threshold in (np.array(0.6), torch.tensor(0.6), np.float32(0.6)):  # numbers in numpy's and torch's clothes
        assert SafetyFilterWrapper(bike(), small_certificate, threshold=threshold).threshold == pytest.approx(0.6)
    with pytest.raises(ValueError, match="epsilons"):
        safe_gym.verify(small_certificate, bike(), safe_gym.VerifySettings(3000, epsilons=np.array([])))
