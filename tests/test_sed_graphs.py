"""SED graphs trace for export (tiny variant): the image + decoder graph with the class features as an input whose
class count stays dynamic, and the text graph, each matching torch in onnxruntime on another input than traced.
(dex-export / Session integration is not wired yet; this keeps the modules exportable.)

Tolerances: onnxruntime runs the same float32 ops with its own kernels; the summation-order argument of
tests/test_sed.py (sqrt(K) * 6e-8 per reduction, ~20 layers in sequence on the decoder path of this small model)
gives ~1e-6 of the logits' scale (|logit| <= 2 here); 1e-5 absolute leaves 10x. The text features are unit
vectors: 1e-5 likewise.
"""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from dex_edge.export.backbones import create_backbone
from dex_edge.export.backbones.sed_text import class_features


class _ImageAndDecoder(torch.nn.Module):
    def __init__(self, adapter) -> None:
        super().__init__()
        self.net = adapter.model

    def forward(self, image: torch.Tensor, text_features: torch.Tensor) -> torch.Tensor:
        return self.net(image, text_features)


def _x(seed: int) -> torch.Tensor:
    return torch.from_numpy(np.random.RandomState(seed).uniform(-1, 1, size=(1, 3, 96, 160)).astype(np.float32))


@torch.no_grad()
def test_image_and_text_graphs_trace_and_match_onnxruntime(tmp_path):
    ort = pytest.importorskip("onnxruntime")
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        ad = create_backbone("sed", variant="tiny")
        tf2, tf3 = ad.encode_text(["road", "car"]), ad.encode_text(["tree", "bicycle", "fence, railing"])
        prompts, counts = ad.prompts(["tree", "fence, railing"])
        tok = ad.tokenize(prompts)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(_ImageAndDecoder(ad).eval(), (_x(0), tf2), str(tmp_path / "img.onnx"), dynamo=False,
                              opset_version=17, input_names=["image", "text_features"], output_names=["logits"],
                              dynamic_axes={"text_features": {0: "N"}, "logits": {1: "N"}})
            torch.onnx.export(ad.text_model(), (tok[:7],), str(tmp_path / "txt.onnx"), dynamo=False,
                              opset_version=17, input_names=["tokens"], output_names=["features"],
                              dynamic_axes={"tokens": {0: "P"}, "features": {0: "P"}})
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        img = ort.InferenceSession(str(tmp_path / "img.onnx"), opts, providers=["CPUExecutionProvider"])
        got = img.run(None, {"image": _x(1).numpy(), "text_features": tf3.numpy()})[0]       # 3 classes, not 2
        ref = ad.logits(_x(1), tf3).numpy()
        assert got.shape == ref.shape == (1, 3, 64, 64)
        assert np.abs(got - ref).max() <= 1e-5
        txt = ort.InferenceSession(str(tmp_path / "txt.onnx"), opts, providers=["CPUExecutionProvider"])
        feats = txt.run(None, {"tokens": tok.numpy()})[0]                                  # 240 prompts, not 7
        ours = class_features(torch.from_numpy(feats), counts, 80)
        ref_t = ad.encode_text(["tree", "fence, railing"])
        assert np.abs(ours.numpy() - ref_t.numpy()).max() <= 1e-5
    finally:
        torch.set_num_threads(n)
