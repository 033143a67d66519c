"""Where a model folder is, by one rule for every command, and the line that says which model was loaded.

A path typed on the command line (`--model`, `--out`, `--parent`) is relative to the working directory, like
every other path on a command line. With no `--model`, the calibration file's `[policy] model_dir` applies: a
relative one is relative to the package root, where the shipped models live (PolicyConfig.model_dir). `mavrl fly`
and `mavrl dry-run` given the same `--model` from the same folder therefore load the same model, and both print
its folder and its manifest's sha256 (which pins every file of the model) and write them into the flight log.
"""

from __future__ import annotations

from pathlib import Path


def cli_path(value: str | Path) -> Path:
    """A path typed on the command line, made absolute against the working directory (`~` expanded)."""
    return Path(value).expanduser().absolute()


def model_dir_for(cli_value: str | Path | None, config_model_dir: str) -> Path:
    """The absolute model folder a command loads: --model if given (working directory), else [policy] model_dir
    (package root)."""
    from mavrl_deploy.policy import resolve_model_dir

    return cli_path(cli_value) if cli_value is not None else resolve_model_dir(config_model_dir).absolute()


def manifest_sha256(model_dir: str | Path) -> str:
    """sha256 of the folder's manifest.json: it lists every file's sha256, so it identifies the whole model."""
    from mavrl_deploy.manifest import MANIFEST_FILE, sha256_file

    return sha256_file(Path(model_dir) / MANIFEST_FILE)


def describe_model(model_dir: str | Path) -> str:
    """"model DIR (manifest sha256 HEX)": what a command prints once it has loaded a model."""
    return f"model {model_dir} (manifest sha256 {manifest_sha256(model_dir)})"


def model_metadata(model_dir: str | Path) -> dict[str, str]:
    """The flight log's metadata entries that name the model flown."""
    return {"model": str(model_dir), "model_manifest_sha256": manifest_sha256(model_dir)}
