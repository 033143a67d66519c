"""A model folder is refused at load, before any link or log is opened, when another user of its group could
rewrite it, or when its manifest's depth_preprocessing is invalid or does not fit the encoder's input."""

from __future__ import annotations

import dataclasses
import json
import os

import pytest
from test_model_integrity import CPU_CFG, REPO_ROOT, exported, model_copy  # noqa: F401 - shared fixtures

from mavrl_deploy.manifest import ManifestError, check_contract, read_manifest, verify_model_dir, write_manifest
from mavrl_deploy.policy import OnnxPolicy


@pytest.mark.parametrize("target, what", [(".", "model folder"), ("encoder.onnx", "model file"),
                                          ("manifest.json", "manifest"), ("torch", "model sub-folder")])
def test_group_writable_model_is_refused(model_copy, target, what):  # noqa: F811
    path = model_copy / target
    if target == "torch":
        # a sub-folder is checked on the way to a listed file inside it
        assert any(k.startswith("torch/") for k in read_manifest(model_copy).files)
    os.chmod(path, os.stat(path).st_mode | 0o020)
    with pytest.raises(ManifestError, match=rf"{what} is writable by its group .*chmod -R g-w"):
        verify_model_dir(model_copy)


def _with_preprocessing(folder, **changes) -> None:
    m = read_manifest(folder)
    write_manifest(folder, dataclasses.replace(m, depth_preprocessing={**m.depth_preprocessing, **changes}))


@pytest.mark.parametrize("changes, needle", [
    ({"size_px": 0}, "field 'size_px' = 0"),
    ({"clip_m": "far"}, "field 'clip_m' = 'far'; expected a float"),
    ({"invalid": "zero"}, "field 'invalid' = 'zero'"),
    ({"interpolation": None}, "field 'interpolation' = None"),
    ({"bogus": 1}, "unknown field 'bogus'"),
    ({"size_px": 128}, "depth_preprocessing.size_px = 128 but the encoder reads 256x256 images"),
])
def test_invalid_depth_preprocessing_is_refused_at_load(model_copy, changes, needle):  # noqa: F811
    _with_preprocessing(model_copy, **changes)
    with pytest.raises(ManifestError) as info:
        OnnxPolicy.load(model_copy, CPU_CFG)
    assert needle in str(info.value) and "manifest.json" in str(info.value), str(info.value)


def test_fly_refuses_it_before_the_link_and_the_log(model_copy, tmp_path, capsys):  # noqa: F811
    from mavrl_deploy.cli import main

    _with_preprocessing(model_copy, size_px=0)
    code = main(["fly", "--config", str(REPO_ROOT / "calibration" / "sim.toml"), "--goal", "5", "0", "2",
                 "--model", str(model_copy), "--mavlink", "udpin:127.0.0.1:9", "--log-dir", str(tmp_path / "logs")])
    err = capsys.readouterr().err
    assert code == 1 and "mavrl fly: cannot load the model:" in err and "size_px" in err, err
    assert not (tmp_path / "logs").exists()


def test_the_shipped_model_passes_both_checks():
    folder = REPO_ROOT / "models" / "default"
    check_contract(verify_model_dir(folder), str(folder / "manifest.json"))
    assert json.loads((folder / "manifest.json").read_text())["depth_preprocessing"]["size_px"] == 256
