"""The space-to-depth form of the encoder's first two convolutions (learning.encoder_stem) is the same function."""

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from torch import nn

from mavrl_deploy.learning.encoder_stem import space_to_depth_stem, stem_matches
from mavrl_deploy.learning.onnx_graphs import EncoderGraph, export_graph
from mavrl_deploy.learning.vae import VAE


def _images(n: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (n, 1, 256, 256), generator=gen).to(torch.float32)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_rewritten_stem_equals_the_vae_encoder(seed):
    torch.manual_seed(seed)
    vae = VAE().eval()
    stem = space_to_depth_stem(vae.encoder, 1.0 / 255.0)
    assert stem is not None
    assert (stem[0].kernel_size, stem[0].stride, stem[0].out_channels) == ((6, 6), (4, 4), 32)
    assert (stem[2].kernel_size, stem[2].stride, stem[2].in_channels) == ((2, 2), (1, 1), 32)
    x = _images(4, seed)
    with torch.no_grad():
        want = vae.encoder(x / 255.0)
        got = stem(x)
    assert got.shape == want.shape == (4, 256, 2, 2)
    assert torch.allclose(got, want, rtol=1e-5, atol=1e-6)


def test_a_stem_the_rewrite_does_not_hold_for_is_left_alone():
    torch.manual_seed(0)
    padded = nn.Sequential(nn.Conv2d(1, 8, 4, 2), nn.ReLU(), nn.Conv2d(8, 16, 4, 2, padding=1))
    stride_one = nn.Sequential(nn.Conv2d(1, 8, 4, 2), nn.ReLU(), nn.Conv2d(8, 16, 3, 1))
    assert space_to_depth_stem(padded) is None
    assert space_to_depth_stem(stride_one) is None
    normed = nn.Sequential(nn.Conv2d(1, 8, 4, 2), nn.BatchNorm2d(8), nn.Conv2d(8, 16, 4, 2))
    assert space_to_depth_stem(normed) is None
    vae = VAE().eval()
    vae.encoder[2] = nn.Conv2d(8, 16, 4, 2, padding=1)       # 127 -> 63 -> 30: the layers after still fit
    graph = EncoderGraph(vae)
    assert not graph.stem_rewritten
    x = _images(1, 3).to(torch.uint8)
    with torch.no_grad():
        assert torch.allclose(graph(x), vae.encode(x.to(torch.float32) / 255.0)[0], rtol=1e-5, atol=1e-6)


def test_a_wrong_rewrite_is_detected_by_the_probe():
    torch.manual_seed(0)
    vae = VAE().eval()
    stem = space_to_depth_stem(vae.encoder, 1.0 / 255.0)
    with torch.no_grad():                                   # two phases swapped: an indexing slip
        stem[2].weight[:, [4, 5]] = stem[2].weight[:, [5, 4]]
    assert not stem_matches(vae.encoder, stem, _images(1, 0), 1.0 / 255.0)
    assert stem_matches(vae.encoder, space_to_depth_stem(vae.encoder, 1.0 / 255.0), _images(1, 0), 1.0 / 255.0)


def test_the_exported_encoder_carries_the_rewrite_and_matches_torch(tmp_path):
    torch.manual_seed(4)
    vae = VAE().eval()
    graph = EncoderGraph(vae)
    assert graph.stem_rewritten
    path = tmp_path / "encoder.onnx"
    export_graph(graph, (torch.zeros(1, 1, 256, 256, dtype=torch.uint8),), path, ["depth_u8"], ["z_vae"])
    convs = [n for n in onnx.load(str(path)).graph.node if n.op_type == "Conv"]
    first = {a.name: list(a.ints) for a in convs[0].attribute}
    assert len(convs) == 6 and first["kernel_shape"] == [6, 6] and first["strides"] == [4, 4]
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    x = _images(3, 5).to(torch.uint8)
    for img in x:
        (z,) = sess.run(None, {"depth_u8": img.numpy().reshape(1, 1, 256, 256)})
        with torch.no_grad():
            want = vae.encode(img.reshape(1, 1, 256, 256).to(torch.float32) / 255.0)[0].numpy()
        np.testing.assert_allclose(z, want, rtol=1e-4, atol=1e-5)
