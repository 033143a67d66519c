"""Model-folder integrity beyond tests/test_policy.py (which covers a world-writable folder, file and
sub-folder, a file whose sha256 differs, an escaping file symlink and an escaping manifest path): an escaping
sub-folder symlink, a manifest that is itself a symlink out, a file swapped after verification, a folder
owned by another user, and `mavrl fly` refusing a tampered model before it opens the MAVLink link.
"""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from mavrl_deploy import policy as policy_module
from mavrl_deploy.config import PolicyConfig
from mavrl_deploy.manifest import MANIFEST_FILE, ManifestError, verify_model_dir
from mavrl_deploy.policy import OnnxPolicy

CPU_CFG = PolicyConfig(providers=("CPUExecutionProvider",), intra_op_threads=1)
REPO_ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A random-weight checkpoint exported to a verified model folder (three graphs + decoder)."""
    torch = pytest.importorskip("torch")
    from mavrl_deploy.learning.checkpoint import make_random_checkpoint
    from mavrl_deploy.learning.export import export_model

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        base = tmp_path_factory.mktemp("integrity")
        ckpt = make_random_checkpoint(base / "ckpt", seed=11)
        rng = np.random.default_rng(0)
        seqs = [(rng.integers(0, 256, (6, 256, 256), dtype=np.uint8), rng.normal(0, 1, (6, 7)).astype(np.float32))]
        export_model(ckpt, base / "model", sequences=seqs, fused="never", log=lambda *_: None)
    finally:
        torch.set_num_threads(threads)
    return base / "model"


@pytest.fixture
def model_copy(exported, tmp_path):
    dst = tmp_path / "m"
    shutil.copytree(exported, dst, symlinks=True)
    return dst


def test_the_exported_copy_loads(model_copy):
    """The baseline every refusal below departs from."""
    assert OnnxPolicy.load(model_copy, CPU_CFG, fused=False).has_decoder


def test_symlinked_sub_folder_escaping_the_model_folder_is_refused(model_copy, tmp_path):
    outside = tmp_path / "elsewhere" / "torch"
    shutil.copytree(model_copy / "torch", outside)        # same bytes: the hashes alone would pass
    shutil.rmtree(model_copy / "torch")
    (model_copy / "torch").symlink_to(outside, target_is_directory=True)
    with pytest.raises(ManifestError, match=r"torch/.*outside the model folder .*a symlink escapes it"):
        verify_model_dir(model_copy)


def test_manifest_symlinked_out_of_the_folder_is_refused(model_copy, tmp_path):
    """The manifest decides how the drone feeds the network: one read from elsewhere is another model."""
    outside = tmp_path / "manifest-elsewhere.json"
    shutil.copy2(model_copy / MANIFEST_FILE, outside)
    (model_copy / MANIFEST_FILE).unlink()
    (model_copy / MANIFEST_FILE).symlink_to(outside)
    with pytest.raises(ManifestError, match="outside the model folder"):
        verify_model_dir(model_copy)


def test_file_swapped_between_verification_and_loading_is_refused(model_copy, monkeypatch):
    """The runtime hashes the very bytes it builds a session from: a valid ONNX file swapped in after
    verify_model_dir passed (here the decoder graph in place of the policy graph) is caught."""
    real_verify = policy_module.verify_model_dir

    def verify_then_swap(root, *args, **kwargs):
        manifest = real_verify(root, *args, **kwargs)
        shutil.copy2(Path(root) / "decoder.onnx", Path(root) / "policy.onnx")
        return manifest

    monkeypatch.setattr(policy_module, "verify_model_dir", verify_then_swap)
    with pytest.raises(ManifestError, match=r"policy\.onnx: sha256 changed while loading; refusing it"):
        OnnxPolicy.load(model_copy, CPU_CFG, fused=False)


def test_world_writable_target_of_an_inside_symlink_is_refused(model_copy):
    shutil.move(model_copy / "decoder.onnx", model_copy / "torch" / "decoder.onnx")
    (model_copy / "decoder.onnx").symlink_to(Path("torch") / "decoder.onnx")
    os.chmod(model_copy / "torch" / "decoder.onnx", 0o666)
    with pytest.raises(ManifestError, match=r"decoder\.onnx: model file is writable by every user \(mode 0666\)"):
        verify_model_dir(model_copy)


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() != 0, reason="chown to another user needs root")
def test_folder_owned_by_another_user_is_refused(model_copy):
    os.chown(model_copy, 54321, -1)
    with pytest.raises(ManifestError, match=r"owned by uid 54321, not by you .*refusing a model another user can rewrite"):
        OnnxPolicy.load(model_copy, CPU_CFG)
    os.chown(model_copy, os.getuid(), -1)
    os.chown(model_copy / "memory.onnx", 54321, -1)
    with pytest.raises(ManifestError, match=r"memory\.onnx: model file is owned by uid 54321"):
        verify_model_dir(model_copy)


@pytest.mark.parametrize("damage", ["hash", "world-writable", "symlink-out"])
def test_mavrl_fly_refuses_a_damaged_model_before_opening_the_link(model_copy, tmp_path, capsys, damage):
    """The daemon entry point: a clear error naming the file, exit 1, and no MAVLink connection made
    (the [mavlink] url points at a port nobody serves; the model is checked first)."""
    from mavrl_deploy.cli import main

    if damage == "hash":
        with open(model_copy / "encoder.onnx", "r+b") as f:
            f.seek(200)
            byte = f.read(1)
            f.seek(200)
            f.write(bytes([byte[0] ^ 0xFF]))
        expected = r"encoder\.onnx: sha256 [0-9a-f]{64} does not match"
    elif damage == "world-writable":
        os.chmod(model_copy, 0o777)
        expected = "model folder is writable by every user"
    else:
        outside = tmp_path / "memory.onnx"
        shutil.move(model_copy / "memory.onnx", outside)
        (model_copy / "memory.onnx").symlink_to(outside)
        expected = r"memory\.onnx: resolves to .*outside the model folder"
    code = main(["fly", "--config", str(REPO_ROOT / "calibration" / "sim.toml"), "--goal", "5", "0", "2",
                 "--model", str(model_copy), "--mavlink", "udpin:127.0.0.1:9", "--log-dir", str(tmp_path / "logs")])
    err = capsys.readouterr().err
    assert code == 1
    assert "mavrl fly: cannot load the model:" in err
    assert re.search(expected, err), err
    assert not (tmp_path / "logs").exists(), "nothing started: no flight log was created"


def test_the_shipped_model_card_and_manifest_name_no_machine_path():
    """What the shipped model says of its origin is the run's name, not a path on the machine that trained it."""
    folder = REPO_ROOT / "models" / "default"
    manifest = verify_model_dir(folder)
    published = manifest.training_config["training"]["published_from"]
    assert not Path(published).is_absolute() and published.startswith("default/"), published
    card = (folder / "MODEL_CARD.md").read_text(encoding="utf-8")
    assert f"| published_from | {published} |" in card
    assert not re.search(r"(^|[\s`(|])/(tmp|home|work|root|var)/", card), "MODEL_CARD.md names a machine path"
