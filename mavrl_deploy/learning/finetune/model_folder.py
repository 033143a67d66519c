"""The parent model's torch weights, and where the fine-tuned model may be written."""

from __future__ import annotations

from pathlib import Path

from mavrl_deploy.learning.finetune.config import TORCH_FILES, FinetuneError


def torch_weights_dir(model_dir: str | Path, torch_dir: str | Path | None = None) -> Path:
    """The folder with vae.pt, memory.pt, policy.pt, config.json for `model_dir` (MODEL/torch unless given)."""
    d = Path(torch_dir) if torch_dir is not None else Path(model_dir) / "torch"
    missing = [f for f in TORCH_FILES if not (d / f).is_file()]
    if missing:
        raise FinetuneError(
            f"{d}: missing {', '.join(missing)}. Fine-tuning needs the model's torch weights (ONNX graphs cannot be "
            f"trained): a model exported by `mavrl export` carries them in its torch/ subfolder; re-export it with "
            f"`mavrl export --checkpoint CHECKPOINT_DIR --out {model_dir}`, or pass --torch DIR with "
            f"{', '.join(TORCH_FILES)}")
    return d


def check_out_dir(out_dir: Path, model_dir: Path, overwrite: bool,
                  inputs: list[tuple[str, Path | None]] | None = None) -> None:
    """learning/output_folder.py's rules, as a FinetuneError: `inputs` names every other path the run reads."""
    from mavrl_deploy.learning.output_folder import OutputFolderError, check_output_folder

    if out_dir.resolve() == model_dir.resolve():
        raise FinetuneError(f"{out_dir}: is the parent model itself; write the fine-tuned model to a new folder (--out)")
    try:
        check_output_folder(out_dir, [("--model", model_dir), *(inputs or [])], overwrite)
    except OutputFolderError as exc:
        raise FinetuneError(str(exc)) from None
