"""mavrl_deploy: the MAVRL flight software (depth -> ONNX VAE+LSTM+policy -> MPC -> MAVLink) and its tools.

The flight path (this package minus `learning/`) imports onnxruntime, never torch.
"""

__version__ = "0.1.0"
