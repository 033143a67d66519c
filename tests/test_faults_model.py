"""A model that outputs NaN, made through the real export path and real files, never gets to fly.

Three layers, each tried with a real torch checkpoint, the real `mavrl export` code and real ONNX Runtime sessions:
- export: a checkpoint whose policy weights are NaN is refused (the parity check runs a neutral input through
  ONNX Runtime first), and nothing is written;
- a model folder whose policy.onnx weights were overwritten with NaN after export (disk corruption, tampering)
  is refused by its manifest sha256 before ONNX Runtime sees it;
- the same folder re-hashed (someone re-published a broken model) is refused by the loader's warm-up step, and
  `mavrl dry-run --model` exits 1 with that reason before it starts the simulator or arms anything.
A model that is finite on the ground and NaN only in flight: tests/test_failsafes.py::test_nan_network_output_brakes
(brake, then land).
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from test_faults_harness import build_models

from mavrl_deploy.config import PACKAGE_ROOT, load_sim_config


@pytest.fixture(scope="session")
def flight_models(tmp_path_factory):
    return build_models(tmp_path_factory.getbasetemp() / "flight-models")


@pytest.fixture(scope="module")
def nan_folder(flight_models, tmp_path_factory):
    """The goal-seeking model with every float initializer of policy.onnx (weights, biases) set to NaN."""
    import onnx
    from onnx import numpy_helper

    dst = tmp_path_factory.mktemp("nan-weights") / "model"
    shutil.copytree(flight_models["goal"], dst)
    path = dst / "policy.onnx"
    model = onnx.load(path)
    for init in model.graph.initializer:
        a = numpy_helper.to_array(init)
        if a.dtype == np.float32 and a.size > 1:
            init.CopyFrom(numpy_helper.from_array(np.full_like(a, np.nan), init.name))
    path.chmod(0o644)
    onnx.save(model, path)
    return dst


def test_export_refuses_a_checkpoint_with_nan_policy_weights(tmp_path):
    import torch

    from mavrl_deploy.learning.checkpoint import load_checkpoint, make_random_checkpoint, save_checkpoint
    from mavrl_deploy.learning.export import export_model
    from mavrl_deploy.learning.export_errors import ExportParityError

    vae, memory, actor, _ = load_checkpoint(make_random_checkpoint(tmp_path / "random", seed=0))
    with torch.no_grad():
        for p in actor.parameters():
            p.fill_(float("nan"))
    ckpt = save_checkpoint(tmp_path / "nan_ckpt", vae, memory, actor, {"training": {"kind": "NaN weights (fault test)"}})
    with pytest.raises(ExportParityError, match="not finite.*NaN/Inf weights"):
        export_model(ckpt, tmp_path / "model", n_sequences=1, steps=20, fused="never", log=lambda *a, **k: None)
    assert not (tmp_path / "model" / "manifest.json").exists()


def test_nan_weights_written_after_export_fail_the_manifest_hash(nan_folder):
    from mavrl_deploy.manifest import ManifestError
    from mavrl_deploy.policy import OnnxPolicy

    with pytest.raises(ManifestError, match=r"policy\.onnx: sha256 .* does not match"):
        OnnxPolicy.load(nan_folder, load_sim_config().policy)


def test_a_rehashed_nan_model_is_refused_at_load_and_the_dry_run_never_starts(nan_folder, tmp_path):
    from mavrl_deploy.manifest import hash_folder, read_manifest, write_manifest
    from mavrl_deploy.policy import OnnxPolicy, PolicyLoadError

    folder = tmp_path / "model"
    shutil.copytree(nan_folder, folder)
    m = read_manifest(folder)
    write_manifest(folder, dataclasses.replace(m, files=hash_folder(folder)))
    with pytest.raises(PolicyLoadError, match="neutral warm-up input policy.onnx output 'action' is not finite"):
        OnnxPolicy.load(folder, load_sim_config().policy)
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "mavrl_deploy.cli", "dry-run", "--model", str(folder), "--out", str(out)],
                       capture_output=True, text=True, timeout=120, env=dict(os.environ, PYTHONPATH=str(PACKAGE_ROOT)))
    assert r.returncode == 1 and "refusing the model" in r.stderr and "not finite" in r.stderr, r.stdout + r.stderr
    assert not (out / "sim.pid").exists()          # the simulator was never started
