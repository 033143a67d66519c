"""Whether a model (its manifest.json) fits the drone's config: the same policy period, an action scale the
airframe can fly, and a depth preprocessing the camera can feed. Checked when a flight loads its model.

A model is trained at one policy period (the training sim_dt: the LSTM's memory horizon is T steps of it), with
one action scale (act_max, applied inside policy.onnx) and one network view (depth_preprocessing). A config that
disagrees flies a different system than the one trained: a [flight] policy_period_s of 0.5 s with a 0.1 s model
passed every other check and crashed in the dry run. Each mismatch names both values.
"""

from __future__ import annotations

import math

from mavrl_deploy.manifest import ManifestError
from mavrl_deploy.records import CameraIntrinsics

GRAVITY_M_S2 = 9.81
# Periods are stored as decimal numbers in JSON and TOML: equal within this.
PERIOD_TOLERANCE_S = 1e-6
# The training config's own copy of a value may differ from the manifest's by rounding only.
SCALE_TOLERANCE = 1e-6


class ModelConfigMismatch(ManifestError):
    """The model in a folder was trained for a different policy period, action scale or camera than the config
    (a ManifestError: the model is not safe to fly with it)."""


def model_config_mismatches(manifest, cfg) -> list[str]:
    """Every way the model of `manifest` (manifest.Manifest) does not fit `cfg` (config.DroneConfig), as sentences."""
    out: list[str] = []
    fl, af, cam = cfg.flight, cfg.airframe, cfg.camera
    period = float(manifest.policy_period_s)
    if abs(period - fl.policy_period_s) > PERIOD_TOLERANCE_S:
        out.append(f"the model steps every policy_period_s = {period:g} s (its training sim_dt) but [flight] "
                   f"policy_period_s = {fl.policy_period_s:g} s")
    scale = tuple(float(v) for v in manifest.action.scale)
    trained = (manifest.training_config or {}).get("act_max")
    if isinstance(trained, list) and (len(trained) != len(scale) or any(
            not isinstance(t, (int, float)) or abs(float(t) - s) > SCALE_TOLERANCE
            for t, s in zip(trained, scale, strict=False))):
        out.append(f"the manifest's action.scale {list(scale)} is not its training config's act_max {trained}")
    trained_period = (manifest.training_config or {}).get("policy_period_s")
    if isinstance(trained_period, (int, float)) and abs(float(trained_period) - period) > PERIOD_TOLERANCE_S:
        out.append(f"the manifest's policy_period_s {period:g} s is not its training config's {trained_period:g} s")
    if len(scale) != 4 or not all(math.isfinite(v) and v > 0.0 for v in scale):
        out.append(f"action.scale {list(scale)}: expected 4 positive finite numbers (ax, ay, az m/s^2, yaw rate rad/s)")
    else:
        tilt_deg = af.max_tilt_deg - cfg.mpc.tilt_margin_deg
        need_deg = math.degrees(math.atan2(max(scale[0], scale[1]), GRAVITY_M_S2))
        if tilt_deg < need_deg:
            out.append(f"the model's horizontal action scale {max(scale[0], scale[1]):g} m/s^2 needs {need_deg:.1f} deg "
                       f"of tilt but [airframe] max_tilt_deg = {af.max_tilt_deg:g} minus [mpc] tilt_margin_deg = "
                       f"{cfg.mpc.tilt_margin_deg:g} allows {tilt_deg:g} deg")
        climb_m_s2 = (af.thrust_to_weight - 1.0) * GRAVITY_M_S2
        if climb_m_s2 < scale[2]:
            out.append(f"the model's vertical action scale {scale[2]:g} m/s^2 exceeds the {climb_m_s2:.2f} m/s^2 that "
                       f"[airframe] thrust_to_weight = {af.thrust_to_weight:g} can climb with")
        if af.max_yaw_rate_rad_s < scale[3]:
            out.append(f"the model's yaw-rate scale {scale[3]:g} rad/s exceeds [airframe] max_yaw_rate_rad_s = "
                       f"{af.max_yaw_rate_rad_s:g}")
    pre = manifest.depth_preprocessing if isinstance(manifest.depth_preprocessing, dict) else {}
    trained_pre = (manifest.training_config or {}).get("depth_preprocessing")
    if isinstance(trained_pre, dict) and trained_pre != pre:
        diff = sorted(k for k in set(pre) | set(trained_pre) if pre.get(k) != trained_pre.get(k))
        out.append("the manifest's depth_preprocessing differs from its training config's in "
                   + ", ".join(f"{k} ({pre.get(k)!r} vs {trained_pre.get(k)!r})" for k in diff))
    k = CameraIntrinsics.from_config(cam)
    hfov = pre.get("hfov_deg")
    if isinstance(hfov, (int, float)) and k.hfov_deg < float(hfov):
        out.append(f"the model's network view is {float(hfov):g} deg wide (depth_preprocessing.hfov_deg) but the "
                   f"[camera] sees {k.hfov_deg:.1f} deg (width_px {cam.width_px}, fx_px {cam.fx_px:g})")
    band = pre.get("valid_vfov_deg")
    if isinstance(band, (int, float)) and isinstance(hfov, (int, float)) and float(band) < float(hfov) \
            and k.vfov_deg < float(band):
        out.append(f"the model reads a {float(band):g} deg vertical band (depth_preprocessing.valid_vfov_deg) but the "
                   f"[camera] sees {k.vfov_deg:.1f} deg (height_px {cam.height_px}, fy_px {cam.fy_px:g})")
    clip = pre.get("clip_m")
    if isinstance(clip, (int, float)) and cam.depth_min_m >= float(clip):
        out.append(f"[camera] depth_min_m = {cam.depth_min_m:g} m is not below the model's clip_m = {float(clip):g} m")
    return out


def check_model_fits_config(manifest, cfg, where: str = "model") -> None:
    """ModelConfigMismatch listing every mismatch (model_config_mismatches), naming `where` and the config."""
    problems = model_config_mismatches(manifest, cfg)
    if problems:
        raise ModelConfigMismatch(f"{where} ({manifest.name}) does not fit the config {cfg.name!r}: "
                                  + "; ".join(problems))


__all__ = ["ModelConfigMismatch", "check_model_fits_config", "model_config_mismatches"]
