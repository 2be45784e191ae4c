"""UnrolledOMP equals omp on the same patches, and exports to ONNX."""

from __future__ import annotations

import io
import warnings

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from dlsr_torch.coding import UnrolledOMP, omp, unrolled_omp
from dlsr_torch.errors import ConfigError, DTypeError, ShapeError

C, SIDE, K = 3, 4, 20


def _problem(dtype, seed=0, height=9, width=10):
    g = torch.Generator().manual_seed(seed)
    d = F.normalize(torch.randn(K, C * SIDE * SIDE, generator=g, dtype=dtype), dim=1)
    image = torch.randn(2, C, height, width, generator=g, dtype=dtype)
    maps = F.conv2d(image, d.view(K, C, SIDE, SIDE))
    patches = F.unfold(image, SIDE).transpose(1, 2).reshape(-1, C * SIDE * SIDE)
    return d, maps, patches


def _as_rows(code_maps):
    return code_maps.permute(0, 2, 3, 1).reshape(-1, code_maps.shape[1])


@pytest.mark.parametrize("n_steps", [1, 4, 7])
def test_equals_omp_on_patches_float64(n_steps):
    d, maps, patches = _problem(torch.float64)
    out = UnrolledOMP(n_steps, d @ d.T)(maps)
    assert out.shape == maps.shape and out.dtype == torch.float64
    torch.testing.assert_close(_as_rows(out), omp(patches, d, n_steps), atol=1e-12, rtol=0)


def test_float32_agrees_with_omp_and_float64():
    d, maps, patches = _problem(torch.float32)
    out = unrolled_omp(maps, d @ d.T, 4)
    assert out.dtype == torch.float32
    torch.testing.assert_close(_as_rows(out), omp(patches, d, 4), atol=1e-5, rtol=0)
    out64 = unrolled_omp(maps.double(), (d @ d.T).double(), 4)
    torch.testing.assert_close(out.double(), out64, atol=1e-4, rtol=0)


def test_module_equals_function_and_gram_argument():
    d, maps, _ = _problem(torch.float64)
    gram = d @ d.T
    module = UnrolledOMP(3, gram)
    torch.testing.assert_close(module(maps), unrolled_omp(maps, gram, 3))
    torch.testing.assert_close(UnrolledOMP(3)(maps, gram), unrolled_omp(maps, gram, 3))
    assert "gram" in module.state_dict()
    assert "n_steps=3" in repr(module)


def test_errors():
    d, maps, _ = _problem(torch.float64)
    gram = d @ d.T
    with pytest.raises(ConfigError, match="no gram buffer"):
        UnrolledOMP(2)(maps)
    with pytest.raises(ConfigError, match="n_steps must be a positive int"):
        UnrolledOMP(0)
    with pytest.raises(ConfigError, match="exceeds the number of atoms"):
        unrolled_omp(maps, gram, K + 1)
    with pytest.raises(ShapeError, match="K differs"):
        unrolled_omp(maps, gram[:10, :10], 2)
    with pytest.raises(ShapeError, match="maps must have shape"):
        unrolled_omp(maps[0], gram, 2)
    with pytest.raises(DTypeError, match="gram has dtype torch.float32"):
        unrolled_omp(maps, gram.float(), 2)


def test_onnx_export_matches_onnxruntime():
    pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    d, maps, _ = _problem(torch.float32)
    module = UnrolledOMP(5, d @ d.T).eval()
    buffer = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # The TorchScript exporter: the default dynamo exporter needs onnxscript, not installed.
        torch.onnx.export(
            module,
            (maps,),
            buffer,
            dynamo=False,
            input_names=["maps"],
            output_names=["codes"],
            opset_version=17,
            dynamic_axes={"maps": {0: "B", 2: "H", 3: "W"}, "codes": {0: "B", 2: "H", 3: "W"}},
        )
    session = ort.InferenceSession(buffer.getvalue(), providers=["CPUExecutionProvider"])
    _, other_maps, _ = _problem(torch.float32, seed=1, height=12, width=11)  # other size: dynamic axes
    got = session.run(None, {"maps": other_maps.numpy()})[0]
    np.testing.assert_allclose(got, module(other_maps).numpy(), atol=1e-4, rtol=0)
