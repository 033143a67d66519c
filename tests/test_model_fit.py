"""A model whose manifest does not fit the config is refused at load, naming both values (model_fit.py): the policy
period, the action scale against the airframe and the training config, the depth preprocessing against the camera.
Before, `[flight] policy_period_s = 0.5` with a model trained at 0.1 s loaded and flew (the dry run crashed)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from mavrl_deploy.config import load_sim_config
from mavrl_deploy.manifest import ManifestError, read_manifest
from mavrl_deploy.model_fit import ModelConfigMismatch, check_model_fits_config, model_config_mismatches

DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "models" / "default"


@pytest.fixture(scope="module")
def manifest():
    return read_manifest(DEFAULT_MODEL)


def _with(cfg, table: str, **values):
    return dataclasses.replace(cfg, **{table: dataclasses.replace(getattr(cfg, table), **values)})


def test_the_shipped_model_fits_the_shipped_configs(manifest):
    from mavrl_deploy.config import load_config

    for path in sorted((DEFAULT_MODEL.parent.parent / "calibration").glob("*.toml")):
        assert model_config_mismatches(manifest, load_config(path)) == [], path


@pytest.mark.parametrize("table,values,needles", [
    ("flight", {"policy_period_s": 0.5}, ("policy_period_s = 0.1 s", "policy_period_s = 0.5 s")),
    ("airframe", {"max_yaw_rate_rad_s": 0.3}, ("yaw-rate scale 0.6 rad/s", "max_yaw_rate_rad_s = 0.3")),
    ("airframe", {"max_tilt_deg": 20.0}, ("4 m/s^2 needs 22.2 deg", "max_tilt_deg = 20 minus")),
    ("airframe", {"thrust_to_weight": 1.05}, ("vertical action scale 1 m/s^2", "thrust_to_weight = 1.05")),
    ("camera", {"fx_px": 800.0}, ("70 deg wide", "sees 55.8 deg")),
    ("camera", {"fy_px": 600.0}, ("58 deg vertical band", "sees 43.6 deg")),
])
def test_each_mismatch_with_the_config_names_both_values(manifest, table, values, needles):
    cfg = _with(load_sim_config(), table, **values)
    problems = model_config_mismatches(manifest, cfg)
    assert len(problems) == 1 and all(n in problems[0] for n in needles), problems
    with pytest.raises(ManifestError, match="does not fit the config"):
        check_model_fits_config(manifest, cfg)


def test_a_manifest_that_disagrees_with_its_own_training_config_is_refused(manifest):
    cfg = load_sim_config()
    scaled = dataclasses.replace(manifest, action=dataclasses.replace(manifest.action, scale=(4.0, 4.0, 1.0, 0.5)))
    (p,) = model_config_mismatches(scaled, cfg)
    assert "action.scale [4.0, 4.0, 1.0, 0.5] is not its training config's act_max [4.0, 4.0, 1.0, 0.6]" in p
    pre = dataclasses.replace(manifest, depth_preprocessing={**manifest.depth_preprocessing, "clip_m": 6.0})
    (p,) = model_config_mismatches(pre, cfg)
    assert "clip_m (6.0 vs 12.0)" in p


def test_load_and_the_flight_loop_refuse_a_period_mismatch(tmp_path):
    from mavrl_deploy.dryrun import load_policy_and_mpc

    cfg = _with(load_sim_config(), "flight", policy_period_s=0.5)
    with pytest.raises(ModelConfigMismatch, match=r"policy_period_s = 0\.1 s .* policy_period_s = 0\.5 s"):
        load_policy_and_mpc(cfg, DEFAULT_MODEL)


def test_mavrl_dry_run_refuses_before_flying(tmp_path, capsys):
    from mavrl_deploy.cli import main
    from mavrl_deploy.dryrun import config_to_toml

    cfg = _with(load_sim_config(), "flight", policy_period_s=0.5)
    path = tmp_path / "slow.toml"
    path.write_text(config_to_toml(cfg), encoding="utf-8")
    rc = main(["dry-run", "--lockstep", "--config", str(path), "--model", str(DEFAULT_MODEL),
               "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 1 and "policy_period_s = 0.5 s" in err and "policy_period_s = 0.1 s" in err, err
    assert not (tmp_path / "out" / "flight.mcap").exists()
