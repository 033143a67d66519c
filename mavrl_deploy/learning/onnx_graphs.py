"""The networks as the ONNX graphs a model folder holds (encoder, memory step, policy, decoder, fused step),
the torch reference step, and tracing one graph to a checked ONNX file."""

from __future__ import annotations

import copy
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from mavrl_deploy.learning.encoder_stem import space_to_depth_stem, stem_matches
from mavrl_deploy.learning.export_errors import ExportError
from mavrl_deploy.learning.vae import IMAGE_SIZE_PX
from mavrl_deploy.manifest import (
    GRAPH_FILES,
)

OPSET = 17  # run in full by ONNX Runtime >= 1.14 and TensorRT >= 8.5 (JetPack 5.1)


class EncoderGraph(nn.Module):
    """depth_u8 (1,1,256,256) uint8 -> z_vae (1,64): the VAE mean of the image scaled to [0,1] as in training.

    The /255 is folded into the first convolution's weights (conv(x / 255, w) = conv(x, w / 255)): one
    elementwise pass over the 65,536 pixels less per tick. The first two convolutions are exported in the
    space-to-depth form of learning.encoder_stem, which ONNX Runtime's CPU kernels run faster. Both change the
    order of the sums only, a few float ulps that the parity check covers.
    """

    def __init__(self, vae: nn.Module):
        super().__init__()
        self.vae = copy.deepcopy(vae)
        scale = 1.0 / 255.0
        probe = torch.randint(0, 256, (1, 1, IMAGE_SIZE_PX, IMAGE_SIZE_PX),
                              generator=torch.Generator().manual_seed(0)).to(torch.float32)
        stem = space_to_depth_stem(self.vae.encoder, scale)
        # A stem the rewrite does not hold for is exported as it is (slower, never wrong).
        self.stem_rewritten = stem is not None and stem_matches(self.vae.encoder, stem, probe, scale)
        if not self.stem_rewritten:
            stem = copy.deepcopy(self.vae.encoder)
            first = next(m for m in stem if isinstance(m, nn.Conv2d))
            with torch.no_grad():
                first.weight.mul_(scale)
        self.convs = stem

    def forward(self, depth_u8: torch.Tensor) -> torch.Tensor:
        return self.vae.fc_mu(self.convs(depth_u8.to(torch.float32)).flatten(1))


class MemoryGraph(nn.Module):
    """One LSTM step with the state explicit: (z_vae, x_t, h, c) -> (z_t, h, c)."""

    def __init__(self, memory: nn.Module):
        super().__init__()
        self.memory = memory

    def forward(self, z_vae: torch.Tensor, x_t: torch.Tensor, h: torch.Tensor, c: torch.Tensor):
        return self.memory.step(z_vae, x_t, h, c)


class MemoryGraphNoState(nn.Module):
    """One LSTM step of a memory trained on z_vae only (state_dim = 0): (z_vae, h, c) -> (z_t, h, c)."""

    def __init__(self, memory: nn.Module):
        super().__init__()
        self.memory = memory

    def forward(self, z_vae: torch.Tensor, h: torch.Tensor, c: torch.Tensor):
        return self.memory.step(z_vae, None, h, c)


class PolicyGraph(nn.Module):
    """(z_t, x_t) -> (action = tanh(mean) * act_max, action_raw = tanh(mean)): the deterministic actor."""

    def __init__(self, actor: nn.Module, act_max: tuple[float, ...]):
        super().__init__()
        self.actor = actor
        self.register_buffer("act_max", torch.tensor(act_max, dtype=torch.float32).view(1, -1))

    def forward(self, z_t: torch.Tensor, x_t: torch.Tensor):
        raw = self.actor(torch.cat([z_t, x_t], dim=-1))
        return raw * self.act_max, raw


class DecoderGraph(nn.Module):
    """z_t (1,256) -> recon (1,3,256,256): recon head -> (past, current, future) latents -> shared VAE decoder."""

    def __init__(self, vae: nn.Module, memory: nn.Module):
        super().__init__()
        self.vae, self.memory = vae, memory

    def forward(self, z_t: torch.Tensor) -> torch.Tensor:
        lat = self.memory.reconstruct_latents(z_t)                  # (1, 3, z)
        img = self.vae.decode(lat.reshape(-1, lat.shape[-1]))       # (3, 1, H, W)
        return img.reshape(1, 3, img.shape[-2], img.shape[-1])


class StepGraph(nn.Module):
    """encoder + memory + policy in one graph: (depth_u8, x_t, h, c) -> (action, action_raw, z_t, z_vae, h, c)."""

    def __init__(self, vae: nn.Module, memory: nn.Module, actor: nn.Module, act_max: tuple[float, ...]):
        super().__init__()
        self.encoder = EncoderGraph(vae)
        self.memory = memory
        self.policy = PolicyGraph(actor, act_max)

    def forward(self, depth_u8: torch.Tensor, x_t: torch.Tensor, h: torch.Tensor, c: torch.Tensor):
        z_vae = self.encoder(depth_u8)
        z_t, h2, c2 = self.memory.step(z_vae, x_t if self.memory.state_dim > 0 else None, h, c)
        action, raw = self.policy(z_t, x_t)
        return action, raw, z_t, z_vae, h2, c2


def torch_reference_step(vae: nn.Module, memory: nn.Module, actor: nn.Module, act_max: torch.Tensor,
                         depth_u8: np.ndarray, x_t: np.ndarray, h: torch.Tensor, c: torch.Tensor):
    """One tick through the torch modules themselves (what parity compares against, and the bench's baseline).

    Returns (action (4,), z_t (256,), h, c) as torch tensors.
    """
    img = torch.from_numpy(depth_u8).reshape(1, 1, *depth_u8.shape).to(torch.float32) / 255.0
    x = torch.from_numpy(np.asarray(x_t, np.float32)).reshape(1, -1)
    z_vae = vae.encode(img)[0]
    z_t, h, c = memory.step(z_vae, x if memory.state_dim > 0 else None, h, c)
    action = actor(torch.cat([z_t, x], dim=-1)) * act_max
    return action[0], z_t[0], h, c


def export_graph(module: nn.Module, args: tuple, path: Path, input_names: list[str], output_names: list[str]) -> None:
    """Trace `module` on `args` to ONNX at OPSET (static shapes) and run onnx.checker on the file; ExportError if it fails."""
    import onnx

    module.eval()
    with warnings.catch_warnings(), torch.no_grad():
        # The TorchScript exporter is the one that needs no extra package (the dynamo one needs onnxscript);
        # it warns that it is deprecated. The graphs are small, static and checked below.
        warnings.simplefilter("ignore")
        torch.onnx.export(module, args, str(path), dynamo=False, opset_version=OPSET, input_names=input_names,
                          output_names=output_names, do_constant_folding=True, export_params=True)
    model = onnx.load(str(path))
    try:
        onnx.checker.check_model(model, full_check=True)
    except onnx.checker.ValidationError as exc:
        raise ExportError(f"{path.name}: onnx.checker rejects the exported graph: {exc}") from exc
    if model.opset_import[0].version != OPSET:
        raise ExportError(f"{path.name}: exported at opset {model.opset_import[0].version}, expected {OPSET}")


def zeros_like_spec(spec) -> torch.Tensor:
    dtype = torch.uint8 if spec.dtype == "uint8" else torch.float32
    if dtype == torch.uint8:
        return torch.full(spec.shape, 128, dtype=dtype)
    return torch.zeros(spec.shape, dtype=dtype)


def export_graphs(tmp: Path, vae, memory, actor, act_max: tuple[float, ...], contract: dict, with_step: bool) -> list[str]:
    def args_of(role: str) -> tuple:
        return tuple(zeros_like_spec(t) for t in contract[role].inputs)

    def names(role: str, kind: str) -> list[str]:
        return [t.name for t in getattr(contract[role], kind)]

    mem_module = MemoryGraph(memory) if memory.state_dim > 0 else MemoryGraphNoState(memory)
    modules = {"encoder": EncoderGraph(vae), "memory": mem_module, "policy": PolicyGraph(actor, act_max),
               "decoder": DecoderGraph(vae, memory)}
    if with_step:
        modules["step"] = StepGraph(vae, memory, actor, act_max)
    for role, module in modules.items():
        export_graph(module, args_of(role), tmp / GRAPH_FILES[role], names(role, "inputs"), names(role, "outputs"))
    return list(modules)
