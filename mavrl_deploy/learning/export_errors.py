"""What a failed export raises."""

from __future__ import annotations


class ExportError(RuntimeError):
    """The export could not be completed (bad checkpoint, unusable output folder, failed checker)."""


class ExportParityError(ExportError):
    """ONNX Runtime and torch disagree by more than the tolerance: the model folder was not written."""
