"""learning/export.py and `mavrl export`: a small checkpoint exported, checked by onnx.checker, parity on rendered depth."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from mavrl_deploy.config import PolicyConfig
from mavrl_deploy.depth import DEFAULT_SPEC
from mavrl_deploy.learning import parity as export_mod
from mavrl_deploy.learning.actor_critic import DeterministicActor
from mavrl_deploy.learning.checkpoint import load_checkpoint, make_random_checkpoint, save_checkpoint
from mavrl_deploy.learning.export import export_model
from mavrl_deploy.learning.export_errors import ExportError, ExportParityError
from mavrl_deploy.learning.memory import MemoryLSTM
from mavrl_deploy.learning.onnx_graphs import OPSET
from mavrl_deploy.learning.parity import parity_sequences
from mavrl_deploy.learning.vae import VAE
from mavrl_deploy.manifest import MANIFEST_FILE, config_sha256, read_manifest, sha256_file, verify_model_dir
from mavrl_deploy.policy import OnnxPolicy

REPO_ROOT = Path(__file__).resolve().parent.parent
CPU_CFG = PolicyConfig(providers=("CPUExecutionProvider",), intra_op_threads=1)
QUIET = {"log": lambda *_: None}


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """torch on 1 thread here (as export and the runtime use); the suite's setting is restored after."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def rendered():
    """One 200-step rendered flight (the export's own parity input)."""
    return parity_sequences(1, 200, seed=11)


@pytest.fixture(scope="module")
def short(rendered):
    return [(rendered[0][0][:10], rendered[0][1][:10])]


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A random-weight checkpoint exported the way `mavrl export` does it: its own rendered 200-step parity run."""
    base = tmp_path_factory.mktemp("export")
    ckpt = make_random_checkpoint(base / "ckpt", seed=5)
    report = export_model(ckpt, base / "models" / "tiny", n_sequences=1, steps=200, fused="always", **QUIET)
    return base, ckpt, report


def test_rendered_parity_input_is_real_depth(rendered):
    depth, x_t = rendered[0]
    assert depth.shape == (200, 256, 256) and depth.dtype == np.uint8
    assert x_t.shape == (200, 7) and x_t.dtype == np.float32 and np.isfinite(x_t).all()
    assert (depth < 100).mean() > 0.02 and (depth == 255).mean() > 0.02, "near obstacles and far background"
    assert np.abs(depth[1:].astype(int) - depth[:-1]).mean() > 1.0, "the view changes as the drone flies"
    assert x_t[0, 0] > x_t[-1, 0], "the drone gets closer to its goal (ln(d_hor + 1) decreases)"


def test_export_writes_every_graph_and_they_pass_the_checker(exported):
    base, _, report = exported
    out = report.out_dir
    for name in ("encoder.onnx", "memory.onnx", "policy.onnx", "decoder.onnx", "step.onnx"):
        model = onnx.load(str(out / name))
        onnx.checker.check_model(model, full_check=True)
        assert model.opset_import[0].version == OPSET == 17
    assert sorted(p.name for p in (out / "torch").iterdir()) == ["config.json", "memory.pt", "policy.pt", "vae.pt"]
    assert not any(p.name.startswith(".tiny.") for p in out.parent.iterdir()), "no temporary folder left behind"


def test_manifest_records_what_the_issue_lists(exported):
    _, ckpt, report = exported
    out = report.out_dir
    m = verify_model_dir(out)
    on_disk = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file() and p.name != MANIFEST_FILE)
    assert sorted(m.files) == on_disk
    for rel, digest in m.files.items():
        assert sha256_file(out / rel) == digest
    enc = m.graphs["encoder"]
    assert (enc.inputs[0].name, enc.inputs[0].dtype, enc.inputs[0].shape) == ("depth_u8", "uint8", (1, 1, 256, 256))
    assert [t.name for t in m.graphs["memory"].inputs] == ["z_vae", "x_t", "h_in", "c_in"]
    assert [t.name for t in m.graphs["memory"].outputs] == ["z_t", "h_out", "c_out"]
    assert m.graphs["decoder"].outputs[0].shape == (1, 3, 256, 256)
    for role, g in m.graphs.items():  # the manifest says what the ONNX file itself declares
        model = onnx.load(str(out / g.file))
        declared = [(i.name, tuple(d.dim_value for d in i.type.tensor_type.shape.dim)) for i in model.graph.input]
        assert declared == [(t.name, t.shape) for t in g.inputs], role
    assert m.action.scale == (4.0, 4.0, 1.0, 0.6) and "heading" in m.action.frame
    assert m.policy_period_s == 0.1
    assert m.memory.horizon_steps == 10 and m.memory.recon_terms == (True, True, False)
    assert m.depth_preprocessing == DEFAULT_SPEC.to_dict()
    cfg = json.loads((ckpt / "config.json").read_text())
    assert m.training_config == cfg and m.training_config_sha256 == config_sha256(cfg)
    assert m.versions["torch"] == torch.__version__ and m.versions["onnx"] == onnx.__version__
    assert m.parent_model is None
    assert m.parity["steps"] == 200 and m.parity["sequences"] == 1 and "rendered" in m.parity["source"]
    assert 0 <= m.parity["max_abs_action_error"] <= 1e-4
    assert m.x_t["version"] == "mavrl-xt-enu-heading-v1" and len(m.x_t["fields"]) == 7


def test_model_card_says_what_it_is(exported):
    card = (exported[2].out_dir / "MODEL_CARD.md").read_text()
    assert "Random weights" in card and "It does not fly" in card
    assert "success rates were not measured" in card
    assert "T = 10 policy steps" in card and "future off" in card
    assert "Known limits" in card and "max |action error|" in card


def test_torch_copy_lets_fine_tuning_start_from_the_model_folder(exported):
    _, ckpt, report = exported
    a, b = load_checkpoint(ckpt), load_checkpoint(report.out_dir / "torch")
    for m1, m2 in zip(a[:3], b[:3], strict=True):
        for (k1, v1), (k2, v2) in zip(m1.state_dict().items(), m2.state_dict().items(), strict=True):
            assert k1 == k2 and torch.equal(v1, v2)


@pytest.mark.slow
def test_exported_folder_runs_in_the_runtime_like_torch(exported, rendered):
    _, ckpt, report = exported
    vae, memory, actor, cfg = load_checkpoint(ckpt)
    pol = OnnxPolicy.load(report.out_dir, CPU_CFG)
    depth, x = rendered[0]
    scale = torch.tensor(cfg["act_max"])
    h, c = memory.initial_state(1)
    worst = 0.0
    with torch.no_grad():
        for t in range(60):
            a_ref, _, h, c = export_mod.torch_reference_step(vae, memory, actor, scale, depth[t], x[t], h, c)
            out = pol.step(depth[t], x[t])
            worst = max(worst, float(np.abs(np.append(out.action.accel_heading_m_s2, out.action.yaw_rate_rad_s)
                                            - a_ref.numpy()).max()))
    assert worst <= 1e-4


def test_parity_failure_writes_nothing(tmp_path, short, monkeypatch):
    ckpt = make_random_checkpoint(tmp_path / "ckpt", seed=1)
    real = export_mod.torch_reference_step

    def off_by_a_bit(*args):  # fault injection: a reference that disagrees by 2e-4 m/s^2 on ax
        action, z_t, h, c = real(*args)
        return action + torch.tensor([2e-4, 0.0, 0.0, 0.0]), z_t, h, c

    monkeypatch.setattr(export_mod, "torch_reference_step", off_by_a_bit)
    with pytest.raises(ExportParityError, match=r"differ by 2\.\d+e-04 .* above the tolerance 0\.0001"):
        export_model(ckpt, tmp_path / "out", sequences=short, **QUIET)
    assert not (tmp_path / "out").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt"], "the temporary folder is removed"


def test_non_finite_network_is_refused(tmp_path, short):
    torch.manual_seed(0)
    actor = DeterministicActor()
    with torch.no_grad():
        actor.action_net.bias[0] = float("nan")
    ckpt = save_checkpoint(tmp_path / "ckpt", VAE(), MemoryLSTM(), actor, {"training": {"kind": "random", "seed": 0}})
    with pytest.raises(ExportParityError, match="not finite"):
        export_model(ckpt, tmp_path / "out", sequences=short, **QUIET)
    assert not (tmp_path / "out").exists()


def test_memory_without_state_input_exports(tmp_path, short):
    torch.manual_seed(2)
    ckpt = save_checkpoint(tmp_path / "ckpt", VAE(), MemoryLSTM(state_dim=0, recon_terms=(True, False, True), horizon_steps=20),
                           DeterministicActor(), {"training": {"kind": "random", "seed": 2}})
    report = export_model(ckpt, tmp_path / "out", sequences=short, fused="never", **QUIET)
    m = report.manifest
    assert [t.name for t in m.graphs["memory"].inputs] == ["z_vae", "h_in", "c_in"]
    assert "step" not in m.graphs and not (tmp_path / "out" / "step.onnx").exists()
    assert m.memory.horizon_steps == 20 and m.memory.recon_terms == (True, False, True)
    assert report.max_abs_action_error <= 1e-4
    pol = OnnxPolicy.load(tmp_path / "out", CPU_CFG)
    assert pol.step(short[0][0][0], short[0][1][0]).z_t.shape == (256,)


def test_reexport_from_the_model_folder_keeps_its_extras(tmp_path, short):
    """The models/default flow: training publishes torch/ (+ eval, curves) into the folder, export fills the rest."""
    folder = tmp_path / "models" / "default"
    make_random_checkpoint(folder / "torch", seed=4)
    (folder / "eval.md").write_text("| group | success |\n|---|---|\n| dense | 0.42 |\n")
    (folder / "curves_stage5_ppo.png").write_bytes(b"\x89PNG fake curve bytes")
    export_model(folder / "torch", folder, sequences=short, **QUIET)
    m = verify_model_dir(folder)
    assert {"eval.md", "curves_stage5_ppo.png", "torch/vae.pt", "encoder.onnx"} <= set(m.files)
    assert "| dense | 0.42 |" in (folder / "MODEL_CARD.md").read_text()
    export_model(folder / "torch", folder, sequences=short, **QUIET)  # and again, over its own previous export
    assert (folder / "curves_stage5_ppo.png").read_bytes() == b"\x89PNG fake curve bytes"
    OnnxPolicy.load(folder, CPU_CFG)


def test_parent_model_and_eval_json_are_recorded(tmp_path, short, exported):
    parent = exported[2].out_dir
    ckpt = make_random_checkpoint(tmp_path / "ckpt", seed=6)
    (ckpt / "eval.json").write_text(json.dumps({"groups": {"sparse": {"episodes": 8, "success": 0.875},
                                                           "dense": {"episodes": 8, "success": 0.5}}}))
    export_model(ckpt, tmp_path / "ft", parent_model_dir=parent, sequences=short, **QUIET)
    m = read_manifest(tmp_path / "ft")
    assert m.parent_model["name"] == "tiny"
    assert m.parent_model["manifest_sha256"] == sha256_file(parent / MANIFEST_FILE)
    card = (tmp_path / "ft" / "MODEL_CARD.md").read_text()
    assert "| sparse | 8 | 0.875 |" in card and "Fine-tuned from `tiny`" in card
    assert (tmp_path / "ft" / "torch" / "eval.json").is_file()


def test_out_folder_that_is_not_a_model_is_refused(tmp_path, short):
    ckpt = make_random_checkpoint(tmp_path / "ckpt", seed=1)
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "todo.txt").write_text("keep me")
    with pytest.raises(ExportError, match="not a model folder"):
        export_model(ckpt, tmp_path / "notes", sequences=short, **QUIET)
    assert (tmp_path / "notes" / "todo.txt").read_text() == "keep me"


def test_cli_export_smoke(tmp_path, capsys):
    from mavrl_deploy.cli import main

    ckpt = make_random_checkpoint(tmp_path / "ckpt", seed=8)
    rc = main(["export", "--checkpoint", str(ckpt), "--out", str(tmp_path / "m"), "--sequences", "1", "--steps", "12",
               "--fused", "never"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    assert "export_max_abs_action_error=" in out.out and "export_fused_step_kept=false" in out.out
    assert read_manifest(tmp_path / "m").parity["steps"] == 12
    assert main(["export", "--checkpoint", str(tmp_path / "nope"), "--out", str(tmp_path / "x")]) == 1
    assert "config.json: missing" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_cli_lists_export():
    res = subprocess.run([sys.executable, "-m", "mavrl_deploy.cli", "export", "--help"], cwd=REPO_ROOT,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "--checkpoint DIR" in res.stdout and "--out DIR" in res.stdout
