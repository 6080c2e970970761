import json
import subprocess
import sys

import pytest


def safe_gym_cli(*args, timeout=600):
    done = subprocess.run([sys.executable, "-m", "safe_gym.cli", *args], capture_output=True, text=True,
                          timeout=timeout)
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


@pytest.fixture(scope="module")
def cert_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "bike.cert"
    printed = safe_gym_cli("certify", "bicycle", "--grid", "7", "7", "5", "7", "5", "-o", str(out))
    assert "written to" in printed
    return out


def test_certify_writes_a_certificate(cert_dir):
    manifest = json.loads((cert_dir / "manifest.json").read_text())
    assert manifest["method"] == "ham-ca" and manifest["provenance"]["grid_shape"] == [7, 7, 5, 7, 5]
    assert (cert_dir / "value.safetensors").exists()


def test_certify_refuses_two_kinds_of_margin(tmp_path):
    done = subprocess.run([sys.executable, "-m", "safe_gym.cli", "certify", "bicycle", "--method", "ham-nn",
                           "--margin", "0.01", "--calibrated-margin", "4", "-o", str(tmp_path / "x")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode != 0 and "not both" in done.stderr and not (tmp_path / "x").exists()


def test_certify_ham_nn_writes_its_networks(tmp_path):
    out, work = tmp_path / "nn.cert", tmp_path / "work"
    args = ("certify", "bicycle", "--method", "ham-nn", "--env-kwargs", '{"envelope": "paper"}', "--grid", "5", "5",
            "5", "5", "5", "--states", "2000", "--controls", "50", "--epochs", "1", "--augment-rounds", "0",
            "--margin", "0.01", "--control-grid", "3", "--work-dir", str(work), "-o", str(out))
    assert "written to" in safe_gym_cli(*args)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["method"] == "ham-nn" and manifest["learned"]
    assert set(manifest["files"]) == {"value.safetensors", "h_net.safetensors", "u_net.safetensors"}
    assert manifest["provenance"]["ham_nn"]["settings"]["n_states"] == 2000
    assert manifest["provenance"]["ham_nn"]["settings"]["margin"] == 0.01
    assert manifest["provenance"]["ham_nn"]["settings"]["control_grid"] == 3
    assert (work / "data" / "chunk_00000.safetensors").exists()
    table = json.loads(safe_gym_cli("evaluate", "bicycle", "--env-kwargs", '{"envelope": "paper"}', "--certificate",
                                    str(out), "--episodes", "2", "--format", "json"))
    assert table[1]["episodes"] == 2


def test_certify_with_the_fvi_baseline(tmp_path):
    out = tmp_path / "fvi.cert"
    safe_gym_cli("certify", "bicycle", "--solver", "deepreach", "--objective", "fvi", "--iterations", "6", "--width",
                 "8", "--points", "32", "--no-verify", "-o", str(out))
    assert json.loads((out / "manifest.json").read_text())["provenance"]["deepreach"]["objective"] == "fvi"


def test_certify_with_deepreach_then_evaluate(tmp_path):
    out = tmp_path / "dr.cert"
    printed = safe_gym_cli("certify", "bicycle", "--solver", "deepreach", "--iterations", "20", "--width", "16",
                           "--points", "100", "--widen", "1", "1", "0", "0", "0", "-o", str(out))
    assert "DeepReach" in printed
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["value_kind"] == "NeuralValue" and manifest["provenance"]["deepreach"]["pretrain_iters"] == 2
    assert manifest["provenance"]["deepreach"]["widen"] == [1.0, 1.0, 0.0, 0.0, 0.0]
    assert manifest["problem"]["state_high"][0] == 5.0  # the env's box; the network's is wider
    table = json.loads(safe_gym_cli("evaluate", "bicycle", "--certificate", str(out), "--episodes", "1",
                                    "--format", "json"))
    assert table[1]["episodes"] == 1
    done = subprocess.run([sys.executable, "-m", "safe_gym.cli", "certify", "bicycle", "--iterations", "5", "-o",
                           str(tmp_path / "x")], capture_output=True, text=True, timeout=120)
    assert done.returncode != 0 and "--solver deepreach" in done.stderr


def test_evaluate_prints_the_table(cert_dir):
    out = safe_gym_cli("evaluate", "bicycle", "--certificate", str(cert_dir), "--agent", "goal",
                       "--episodes", "2", "--format", "json")
    rows = json.loads(out)
    assert [r["label"].split(" ")[0] for r in rows] == ["unfiltered", "filtered"] and rows[0]["episodes"] == 2


def test_train_through_the_filter_then_evaluate_the_saved_agent(cert_dir, tmp_path):
    model = tmp_path / "agent"
    printed = safe_gym_cli("train", "bicycle", "--certificate", str(cert_dir), "--steps", "300", "-o", str(model))
    assert "0 failures" in printed and (tmp_path / "agent.zip").is_file()
    rows = json.loads(safe_gym_cli("evaluate", "bicycle", "--certificate", str(cert_dir), "--agent",
                                   f"ppo:{tmp_path / 'agent.zip'}", "--episodes", "2", "--format", "json"))
    assert len(rows) == 1 and rows[0]["label"].startswith("V's margin observed, filtered")
    assert rows[0]["failures"] == 0


def test_train_refuses_before_training(cert_dir, tmp_path):
    notes = tmp_path / "notes.txt"
    notes.write_text("mine")
    for args, said in [(("-o", str(tmp_path / "m.zip")), "needs --certificate"),
                       (("--certificate", str(cert_dir), "-o", str(notes), "--overwrite"), "not a model file")]:
        done = subprocess.run([sys.executable, "-m", "safe_gym.cli", "train", "bicycle", *args], capture_output=True,
                              text=True, timeout=120)
        assert done.returncode == 2 and said in done.stderr, done.stderr
    assert notes.read_text() == "mine"


def test_demo_writes_report_and_plot(tmp_path):
    out = tmp_path / "demo"
    printed = safe_gym_cli("demo", "--out", str(out), "--grid", "7", "7", "5", "7", "5", "--episodes", "2")
    assert "| label |" in printed
    assert (out / "report.md").read_text().startswith("# safe-gym demo")
    assert (out / "brt_slice.png").stat().st_size > 10_000 and (out / "bicycle.cert" / "manifest.json").exists()


def test_check_and_help():
    table = safe_gym_cli("check", "--pairs", "200")
    corners = next(line for line in table.splitlines() if line.startswith("| Ham-CA corners"))
    assert float(corners.split("|")[3]) < 1e-8  # max relative error against the white-box H
    assert "certify" in safe_gym_cli("--help")


def test_verify_with_the_grid_policy_writes_a_second_certificate(cert_dir, tmp_path):
    out = tmp_path / "grid.cert"
    printed = safe_gym_cli("verify", "bicycle", "--certificate", str(cert_dir), "--samples", "3000",
                           "--epsilon", "0.01", "--grid-policy", "3", "-o", str(out))
    assert "written to" in printed
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["policy"] == {"method": "grid", "options": {"nodes": 3}} and manifest["epsilon"] == 0.01
    assert "policy" not in json.loads((cert_dir / "manifest.json").read_text())  # the input is left as it was
    done = subprocess.run([sys.executable, "-m", "safe_gym.cli", "verify", "bicycle", "--certificate", str(cert_dir),
                           "--grid-policy", "3"], capture_output=True, text=True, timeout=120)
    assert done.returncode != 0 and "name it with -o" in done.stderr
    done = subprocess.run([sys.executable, "-m", "safe_gym.cli", "verify", "bicycle", "--certificate", str(cert_dir),
                           "--grid-policy", "1", "-o", str(tmp_path / "one.cert")], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 2 and "--grid-policy: must be an integer >= 2" in done.stderr
    assert not (tmp_path / "one.cert").exists()
    done = subprocess.run([sys.executable, "-m", "safe_gym.cli", "verify", "bicycle", "--certificate", str(cert_dir),
                           "--guard", "2", "-o", str(tmp_path / "guarded.cert")], capture_output=True, text=True,
                          timeout=120)  # the guard looks ahead from a full state: the bicycle has none
    assert done.returncode != 0 and "full_state" in done.stderr and not (tmp_path / "guarded.cert").exists()


def test_verify_keeps_its_rollouts_in_a_checkpoint(cert_dir, tmp_path):
    kept = tmp_path / "rollouts.safetensors"
    args = ("verify", "bicycle", "--certificate", str(cert_dir), "--samples", "2500", "--epsilon", "0.01",
            "--checkpoint", str(kept), "-o")
    first = safe_gym_cli(*args, str(tmp_path / "a.cert"))
    assert kept.exists()
    again = safe_gym_cli(*args, str(tmp_path / "b.cert"))  # read back: the same table
    assert first.splitlines()[2] == again.splitlines()[2]
    a, b = (json.loads((tmp_path / n / "manifest.json").read_text())["threshold"] for n in ("a.cert", "b.cert"))
    assert a == b
