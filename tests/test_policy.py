"""policy.py and manifest.py: a real exported model through real ONNX Runtime sessions, parity with torch, and every refusal."""

import copy
import dataclasses
import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from mavrl_deploy.config import PACKAGE_ROOT, PolicyConfig
from mavrl_deploy.learning.actor_critic import DeterministicActor
from mavrl_deploy.learning.checkpoint import load_checkpoint, make_random_checkpoint
from mavrl_deploy.learning.export import export_model
from mavrl_deploy.learning.onnx_graphs import EncoderGraph, PolicyGraph, StepGraph, export_graph, torch_reference_step
from mavrl_deploy.manifest import (
    MANIFEST_FILE,
    ManifestError,
    hash_folder,
    manifest_from_dict,
    read_manifest,
    verify_model_dir,
    write_manifest,
)
from mavrl_deploy.policy import (
    NonFiniteOutputError,
    OnnxPolicy,
    PolicyInputError,
    PolicyLoadError,
    choose_providers,
    resolve_model_dir,
)

REPO_ROOT = Path(__file__).resolve().parent.parent
CPU_CFG = PolicyConfig(providers=("CPUExecutionProvider",), intra_op_threads=1)


def _smooth_depth_sequence(rng: np.random.Generator, steps: int) -> np.ndarray:
    """Depth-like uint8 images: a far background with drifting near blobs and some invalid (0) pixels."""
    yy, xx = np.mgrid[0:256, 0:256].astype(np.float32)
    out = np.empty((steps, 256, 256), np.uint8)
    centres = rng.uniform(40, 216, (3, 2))
    for t in range(steps):
        img = np.full((256, 256), 230.0, np.float32) - 0.2 * yy
        for k, (cx, cy) in enumerate(centres):
            r2 = (xx - cx - 2.0 * t * (k - 1)) ** 2 + (yy - cy) ** 2
            img = np.where(r2 < (25 + 10 * k) ** 2, 40.0 + 30 * k, img)
        img[rng.uniform(size=img.shape) < 0.02] = 0.0
        out[t] = np.clip(img, 0, 255).astype(np.uint8)
    return out


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """torch on 1 thread here (as export and the runtime use); the suite's setting is restored after."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A random-weight checkpoint exported with the fused step kept, and the torch modules it came from."""
    base = tmp_path_factory.mktemp("policy")
    ckpt = make_random_checkpoint(base / "ckpt", seed=3)
    rng = np.random.default_rng(0)
    seqs = [(_smooth_depth_sequence(rng, 30), rng.normal(0, 1, (30, 7)).astype(np.float32))]
    export_model(ckpt, base / "model", sequences=seqs, fused="always", log=lambda *_: None)
    vae, memory, actor, cfg = load_checkpoint(ckpt)
    return base / "model", (vae, memory, actor, cfg)


@pytest.fixture
def model_copy(exported, tmp_path):
    dst = tmp_path / "m"
    shutil.copytree(exported[0], dst, symlinks=True)
    return dst


def _resign(folder: Path, **changes) -> None:
    """Rewrite the manifest over the folder's current files (what an attacker with write access could do)."""
    m = read_manifest(folder)
    write_manifest(folder, dataclasses.replace(m, files=hash_folder(folder), **changes))


def _sequence(steps=25, seed=1):
    rng = np.random.default_rng(seed)
    return _smooth_depth_sequence(rng, steps), rng.normal(0, 1, (steps, 7)).astype(np.float32)


# ------------------------------------------------------------------------------------------ running


@pytest.mark.parametrize("fused", [False, True], ids=["split", "fused"])
def test_step_matches_torch_with_memory_carried(exported, fused):
    folder, (vae, memory, actor, cfg) = exported
    pol = OnnxPolicy.load(folder, CPU_CFG, fused=fused)
    assert pol.fused is fused and pol.providers == ["CPUExecutionProvider"]
    depth, x = _sequence()
    scale = torch.tensor(cfg["act_max"])
    h, c = memory.initial_state(1)
    with torch.no_grad():
        for t in range(len(depth)):
            a_ref, z_ref, h, c = torch_reference_step(vae, memory, actor, scale, depth[t], x[t], h, c)
            out = pol.step(depth[t], x[t])
            action = np.append(out.action.accel_heading_m_s2, out.action.yaw_rate_rad_s)
            np.testing.assert_allclose(action, a_ref.numpy(), atol=1e-4, rtol=0)
            np.testing.assert_allclose(out.z_t, z_ref.numpy(), atol=1e-5, rtol=0)
            np.testing.assert_allclose(pol.state[0][0, 0], h.numpy()[0, 0], atol=1e-5, rtol=0)
    assert out.action_raw.shape == (4,) and np.all(np.abs(out.action_raw) <= 1.0)
    np.testing.assert_allclose(action, out.action_raw * np.array(cfg["act_max"]), rtol=1e-6, atol=1e-6)
    assert out.z_t.shape == (256,) and out.z_vae.shape == (64,)
    with torch.no_grad():
        mu = vae.encode(torch.from_numpy(depth[-1]).float().reshape(1, 1, 256, 256) / 255.0)[0][0].numpy()
    np.testing.assert_allclose(out.z_vae, mu, atol=1e-5, rtol=0)


@pytest.mark.parametrize("fused", [False, True], ids=["split", "fused"])
def test_encode_then_step_encoded_is_one_step(exported, fused):
    """The flight loop's split tick (the depth worker encodes each frame, the policy step steps the memory on the
    code) flies what step() flies, with the memory carried the same."""
    folder = exported[0]
    whole, split = OnnxPolicy.load(folder, CPU_CFG, fused=fused), OnnxPolicy.load(folder, CPU_CFG, fused=fused)
    depth, x = _sequence(steps=12, seed=4)
    for t in range(len(depth)):
        a, z = whole.step(depth[t], x[t]), split.encode(depth[t])
        b = split.step_encoded(z, x[t])
        assert z.shape == (64,) and z.dtype == np.float32
        tol = 1e-5 if fused else 0.0           # the fused graph against the three graphs: float rounding only
        np.testing.assert_allclose(b.action.accel_heading_m_s2, a.action.accel_heading_m_s2, atol=tol, rtol=0)
        np.testing.assert_allclose(b.z_t, a.z_t, atol=tol, rtol=0)
        np.testing.assert_allclose(b.z_vae, a.z_vae, atol=tol, rtol=0)
        np.testing.assert_allclose(split.state[0], whole.state[0], atol=tol, rtol=0)
    with pytest.raises(PolicyInputError, match="z_vae must have shape"):
        split.step_encoded(np.zeros(63, np.float32), x[0])
    with pytest.raises(PolicyInputError, match="policy.encode: depth_u8"):
        split.encode(np.zeros((128, 128), np.uint8))


def test_prime_warms_the_graphs_without_touching_the_memory(exported):
    """FlightLoop primes the memory and policy graphs before a policy tick: the steps that follow are the same."""
    primed, plain = OnnxPolicy.load(exported[0], CPU_CFG), OnnxPolicy.load(exported[0], CPU_CFG)
    depth, x = _sequence(steps=6, seed=5)
    for t in range(len(depth)):
        h_before = primed.state[0].copy()
        assert primed.prime()
        np.testing.assert_array_equal(primed.state[0], h_before)
        z = plain.encode(depth[t])
        a, b = primed.step_encoded(z, x[t]), plain.step_encoded(z, x[t])
        np.testing.assert_array_equal(a.action_raw, b.action_raw)
        np.testing.assert_array_equal(primed.state[1], plain.state[1])


def test_memory_is_carried_and_reset_clears_it(exported):
    pol = OnnxPolicy.load(exported[0], CPU_CFG)
    depth, x = _sequence(steps=8)
    first = [pol.step(depth[t], x[t]) for t in range(8)]
    h_after = pol.state[0]
    assert np.abs(h_after).max() > 0
    again = pol.step(depth[0], x[0])
    assert np.abs(again.z_t - first[0].z_t).max() > 1e-4, "same input after 8 steps must differ: the LSTM remembers"
    pol.reset()
    assert not np.any(pol.state[0]) and not np.any(pol.state[1])
    replay = [pol.step(depth[t], x[t]) for t in range(8)]
    for a, b in zip(first, replay, strict=True):
        np.testing.assert_array_equal(a.z_t, b.z_t)
        np.testing.assert_array_equal(a.action.accel_heading_m_s2, b.action.accel_heading_m_s2)


def test_reconstruct_matches_torch_decoder(exported):
    folder, (vae, memory, _, _) = exported
    pol = OnnxPolicy.load(folder, CPU_CFG)
    depth, x = _sequence(steps=4)
    for t in range(4):
        out = pol.step(depth[t], x[t])
    rec = pol.reconstruct(out.z_t)
    assert rec.trained == (True, True, False)
    with torch.no_grad():
        lat = memory.reconstruct_latents(torch.from_numpy(out.z_t)[None])[0]
        ref = np.clip(np.rint(vae.decode(lat).numpy()[:, 0] * 255), 0, 255)
    for k, img in enumerate((rec.past_u8, rec.current_u8, rec.future_u8)):
        assert img.shape == (256, 256) and img.dtype == np.uint8
        assert np.abs(img.astype(int) - ref[k]).max() <= 1  # rounding of values a float ulp apart


def test_step_rejects_bad_inputs(exported):
    pol = OnnxPolicy.load(exported[0], CPU_CFG)
    depth, x = _sequence(steps=1)
    with pytest.raises(PolicyInputError, match="uint8"):
        pol.step(depth[0].astype(np.float32), x[0])
    with pytest.raises(PolicyInputError, match=r"\[256, 256\]"):
        pol.step(depth[0][:128], x[0])
    with pytest.raises(PolicyInputError, match="shape"):
        pol.step(depth[0], x[0][:6])
    bad = x[0].copy()
    bad[3] = np.nan
    with pytest.raises(PolicyInputError, match="not finite"):
        pol.step(depth[0], bad)
    assert not np.any(pol.state[0]), "a refused input must not advance the memory"
    z = pol.encode(depth[0])
    z[7] = np.inf
    with pytest.raises(PolicyInputError, match="z_vae is not finite"):
        pol.step_encoded(z, x[0])
    assert not np.any(pol.state[0]), "a refused code must not advance the memory"


def test_non_finite_output_raises_typed_error_and_keeps_memory(model_copy):
    torch.manual_seed(0)
    actor = DeterministicActor()
    with torch.no_grad():
        actor.action_net.bias[1] = float("nan")
    export_graph(PolicyGraph(actor, (4.0, 4.0, 1.0, 0.6)), (torch.zeros(1, 256), torch.zeros(1, 7)),
                 model_copy / "policy.onnx", ["z_t", "x_t"], ["action", "action_raw"])
    _resign(model_copy)
    with pytest.raises(PolicyLoadError, match="warm-up"):
        OnnxPolicy.load(model_copy, CPU_CFG, fused=False)
    pol = OnnxPolicy.load(model_copy, CPU_CFG, fused=False, warmup_steps=0)
    depth, x = _sequence(steps=1)
    with pytest.raises(NonFiniteOutputError) as err:
        pol.step(depth[0], x[0])
    assert err.value.graph == "policy" and err.value.output == "action"
    assert not np.any(pol.state[0]) and not np.any(pol.state[1]), "memory must not advance on a non-finite tick"


def test_non_finite_encoder_output_in_the_fused_step_is_caught(model_copy, exported):
    # The LSTM kernel clamps its gate inputs, so a NaN code comes out of it as a finite memory and action:
    # only the check on z_vae itself sees it.
    vae, memory, actor, cfg = (copy.deepcopy(m) for m in exported[1])
    with torch.no_grad():
        vae.fc_mu.bias[5] = float("nan")
    depth, x = _sequence(steps=1)
    step = StepGraph(vae, memory, actor, tuple(cfg["act_max"]))
    export_graph(step, (torch.from_numpy(depth[0]).reshape(1, 1, 256, 256), torch.from_numpy(x[:1]),
                        *memory.initial_state(1)),
                 model_copy / "step.onnx", ["depth_u8", "x_t", "h_in", "c_in"],
                 ["action", "action_raw", "z_t", "z_vae", "h_out", "c_out"])
    _resign(model_copy)
    pol = OnnxPolicy.load(model_copy, CPU_CFG, fused=True, warmup_steps=0)
    with pytest.raises(NonFiniteOutputError) as err:
        pol.step(depth[0], x[0])
    assert err.value.graph == "step" and err.value.output == "z_vae"
    assert not np.any(pol.state[0]) and not np.any(pol.state[1]), "memory must not advance on a non-finite tick"


# ------------------------------------------------------------------------------------------ refusals


def test_missing_file_is_refused(model_copy):
    (model_copy / "memory.onnx").unlink()
    with pytest.raises(ManifestError, match=r"memory\.onnx: missing"):
        OnnxPolicy.load(model_copy, CPU_CFG)


def test_missing_manifest_and_folder_are_refused(model_copy, tmp_path):
    with pytest.raises(ManifestError, match="does not exist"):
        OnnxPolicy.load(tmp_path / "nowhere", CPU_CFG)
    (model_copy / MANIFEST_FILE).unlink()
    with pytest.raises(ManifestError, match="manifest.json: missing"):
        OnnxPolicy.load(model_copy, CPU_CFG)


def test_tampered_file_is_refused(model_copy):
    with open(model_copy / "policy.onnx", "ab") as f:
        f.write(b"\0")
    with pytest.raises(ManifestError, match=r"policy\.onnx: sha256 .* does not match"):
        OnnxPolicy.load(model_copy, CPU_CFG)


def test_tampered_torch_weights_are_refused(model_copy):
    with open(model_copy / "torch" / "policy.pt", "ab") as f:
        f.write(b"\0")
    with pytest.raises(ManifestError, match=r"torch/policy\.pt: sha256"):
        verify_model_dir(model_copy)


def test_edited_training_config_is_refused(model_copy):
    d = json.loads((model_copy / MANIFEST_FILE).read_text())
    d["training_config"]["act_max"] = [8.0, 8.0, 2.0, 1.2]
    (model_copy / MANIFEST_FILE).write_text(json.dumps(d))
    with pytest.raises(ManifestError, match="training_config_sha256"):
        OnnxPolicy.load(model_copy, CPU_CFG)


def test_manifest_shape_not_matching_contract_is_refused(model_copy):
    d = json.loads((model_copy / MANIFEST_FILE).read_text())
    d["graphs"]["policy"]["inputs"][1]["shape"] = [1, 8]
    (model_copy / MANIFEST_FILE).write_text(json.dumps(d))
    with pytest.raises(ManifestError, match=r"graphs\.policy\.inputs .* x_t float32\[1, 8\]"):
        OnnxPolicy.load(model_copy, CPU_CFG)


def test_graph_with_wrong_shape_is_refused_even_when_resigned(model_copy):
    torch.manual_seed(0)
    actor = DeterministicActor(obs_dim=264)
    export_graph(PolicyGraph(actor, (4.0, 4.0, 1.0, 0.6)), (torch.zeros(1, 256), torch.zeros(1, 8)),
                 model_copy / "policy.onnx", ["z_t", "x_t"], ["action", "action_raw"])
    _resign(model_copy)
    with pytest.raises(PolicyLoadError, match=r"policy\.onnx: input 'x_t' is float32\[1, 8\]; the manifest says float32\[1, 7\]"):
        OnnxPolicy.load(model_copy, CPU_CFG, fused=False)


def test_graph_with_wrong_dtype_is_refused_even_when_resigned(model_copy, exported):
    class FloatInputEncoder(EncoderGraph):
        def forward(self, depth_u8):
            return self.vae.encode(depth_u8 / 255.0)[0]

    export_graph(FloatInputEncoder(exported[1][0]), (torch.zeros(1, 1, 256, 256),), model_copy / "encoder.onnx",
                 ["depth_u8"], ["z_vae"])
    _resign(model_copy)
    with pytest.raises(PolicyLoadError,
                       match=r"encoder\.onnx: input 'depth_u8' is float32\[1, 1, 256, 256\]; the manifest says uint8"):
        OnnxPolicy.load(model_copy, CPU_CFG, fused=False)


def test_world_writable_folder_or_file_is_refused(model_copy):
    os.chmod(model_copy, 0o777)
    with pytest.raises(ManifestError, match="model folder is writable by every user"):
        OnnxPolicy.load(model_copy, CPU_CFG)
    os.chmod(model_copy, 0o755)
    os.chmod(model_copy / "encoder.onnx", 0o666)
    with pytest.raises(ManifestError, match=r"encoder\.onnx: model file is writable by every user"):
        OnnxPolicy.load(model_copy, CPU_CFG)
    os.chmod(model_copy / "encoder.onnx", 0o644)
    os.chmod(model_copy / "torch", 0o757)
    with pytest.raises(ManifestError, match="model sub-folder is writable by every user"):
        verify_model_dir(model_copy)


def test_symlink_escaping_the_folder_is_refused(model_copy, tmp_path):
    outside = tmp_path / "outside.onnx"
    shutil.copy2(model_copy / "decoder.onnx", outside)  # same bytes, so the hash alone would pass
    (model_copy / "decoder.onnx").unlink()
    (model_copy / "decoder.onnx").symlink_to(outside)
    with pytest.raises(ManifestError, match="outside the model folder"):
        OnnxPolicy.load(model_copy, CPU_CFG)


def test_symlink_inside_the_folder_and_symlinked_folder_are_accepted(model_copy, tmp_path):
    shutil.move(model_copy / "decoder.onnx", model_copy / "torch" / "decoder.onnx")
    (model_copy / "decoder.onnx").symlink_to(Path("torch") / "decoder.onnx")
    _resign(model_copy)
    link = tmp_path / "link"
    link.symlink_to(model_copy, target_is_directory=True)
    pol = OnnxPolicy.load(link, CPU_CFG)
    assert pol.has_decoder and pol.model_dir == model_copy.resolve()


def test_manifest_path_escape_is_refused(model_copy):
    d = json.loads((model_copy / MANIFEST_FILE).read_text())
    d["files"]["../evil.onnx"] = "0" * 64
    (model_copy / MANIFEST_FILE).write_text(json.dumps(d))
    with pytest.raises(ManifestError, match="not a relative path inside the model folder"):
        verify_model_dir(model_copy)


def test_fused_required_without_step_graph_is_refused(model_copy):
    m = read_manifest(model_copy)
    (model_copy / "step.onnx").unlink()
    _resign(model_copy, graphs={k: g for k, g in m.graphs.items() if k != "step"})
    with pytest.raises(PolicyLoadError, match="no step.onnx"):
        OnnxPolicy.load(model_copy, CPU_CFG, fused=True)
    assert OnnxPolicy.load(model_copy, CPU_CFG).fused is False


def test_other_state_vector_definition_is_refused(model_copy):
    m = read_manifest(model_copy)
    _resign(model_copy, x_t={**m.x_t, "version": "reference-rfu-v0"})
    with pytest.raises(PolicyLoadError, match="x_t.version is 'reference-rfu-v0'"):
        OnnxPolicy.load(model_copy, CPU_CFG)


def test_depth_spec_comes_from_the_manifest(exported):
    from mavrl_deploy.depth import DEFAULT_SPEC

    assert OnnxPolicy.load(exported[0], CPU_CFG).depth_spec == DEFAULT_SPEC


def test_manifest_field_errors_name_the_field(exported):
    d = json.loads((exported[0] / MANIFEST_FILE).read_text())
    for mutate, pattern in [
        (lambda x: x.pop("action"), "missing field 'action'"),
        (lambda x: x.update(format="other/2"), "format 'other/2'"),
        (lambda x: x["graphs"].pop("memory"), r"graphs\.memory is missing"),
        (lambda x: x["graphs"]["encoder"]["inputs"][0].update(dtype="float64"), "dtype 'float64'"),
        (lambda x: x["graphs"]["encoder"]["inputs"][0].update(shape=[1, -1, 256, 256]), "static shapes only"),
        (lambda x: x.update(policy_period_s=3.0), "policy_period_s = 3.0"),
        (lambda x: x["memory"]["recon_terms"].pop("future"), "recon_terms"),
        (lambda x: x["files"].update({"encoder.onnx": "abc"}), "not a sha256"),
    ]:
        bad = json.loads(json.dumps(d))
        mutate(bad)
        with pytest.raises(ManifestError, match=pattern):
            manifest_from_dict(bad, "m.json")


def test_manifest_round_trips(exported):
    m = read_manifest(exported[0])
    assert manifest_from_dict(json.loads(json.dumps(m.to_dict()))) == m


# ------------------------------------------------------------------------------------------ providers, config


def test_provider_fallback_is_logged(exported, caplog):
    caplog.set_level(logging.WARNING, logger="mavrl_deploy.policy")
    assert choose_providers(["CUDAExecutionProvider", "CPUExecutionProvider"], ["CPUExecutionProvider"]) == [
        "CPUExecutionProvider"]
    assert "CUDAExecutionProvider is not available" in caplog.text
    cfg = PolicyConfig(providers=("TensorrtExecutionProvider", "CUDAExecutionProvider"), intra_op_threads=1)
    caplog.clear()
    pol = OnnxPolicy.load(exported[0], cfg)
    if "CUDAExecutionProvider" not in pol.providers:  # a CPU-only onnxruntime build, as in CI
        assert pol.providers == ["CPUExecutionProvider"]
        assert "none of the requested providers" in caplog.text and "TensorrtExecutionProvider" in caplog.text


def test_unknown_provider_name_is_an_error():
    with pytest.raises(PolicyLoadError, match="unknown execution provider 'CUDA'"):
        choose_providers(["CUDA"])


def test_model_dir_from_config_and_relative_paths(exported):
    assert resolve_model_dir("models/default") == PACKAGE_ROOT / "models" / "default"
    assert resolve_model_dir(exported[0]) == exported[0]
    pol = OnnxPolicy.load(cfg=dataclasses.replace(CPU_CFG, model_dir=str(exported[0])))
    assert pol.manifest.name == "model"


def test_policy_module_never_imports_torch(exported):
    code = (
        "import sys, numpy as np\n"
        "import mavrl_deploy.policy as p\n"
        "assert 'torch' not in sys.modules, 'import pulled in torch'\n"
        f"pol = p.OnnxPolicy.load({str(exported[0])!r})\n"
        "out = pol.step(np.full((256, 256), 100, np.uint8), np.zeros(7, np.float32))\n"
        "rec = pol.reconstruct(out.z_t)\n"
        "assert 'torch' not in sys.modules, 'running pulled in torch'\n"
        "print('ok', out.action.accel_heading_m_s2.shape)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "ok (3,)" in res.stdout
