"""ONNX export of the single-step policy graph, with the LSTM state as explicit inputs and outputs.

Graph: x (1, 1, 18) normalised slave response, h0, c0 (layers, 1, hidden) -> y (1, 1, 18) normalised master
response, h1, c1. The normaliser is not in the graph; its bounds are stored as metadata (JSON) so a runtime outside
Python can apply it.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import torch
from torch import nn

from kinova_bcil.errors import LearningError, first_line
from kinova_bcil.fileio import atomic_path
from kinova_bcil.learning.checkpoint import SCHEMA, SCHEMA_VERSION, load_checkpoint
from kinova_bcil.learning.model import BcilLSTM

OPSET = 17


class _StepGraph(nn.Module):
    def __init__(self, model: BcilLSTM) -> None:
        super().__init__()
        self.model = model

    def forward(
        self, x: torch.Tensor, h0: torch.Tensor, c0: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        y, (h1, c1) = self.model(x, (h0, c0))
        return y, h1, c1


def export_onnx_model(model: BcilLSTM, path: Path | str, metadata: dict[str, str] | None = None) -> Path:
    """Write `model` as a single-step ONNX graph to `path` (atomically)."""
    cfg = model.cfg
    graph = _StepGraph(model.cpu().float().eval())
    args = (
        torch.zeros(1, 1, cfg.input_size),
        torch.zeros(cfg.num_layers, 1, cfg.hidden_size),
        torch.zeros(cfg.num_layers, 1, cfg.hidden_size),
    )
    target = Path(path)
    try:
        with atomic_path(target) as tmp, warnings.catch_warnings():
            # The TorchScript exporter is deprecated in favour of dynamo, which needs onnxscript (not a dependency).
            warnings.simplefilter("ignore")
            torch.onnx.export(
                graph,
                args,
                str(tmp),
                dynamo=False,
                input_names=["x", "h0", "c0"],
                output_names=["y", "h1", "c1"],
                opset_version=OPSET,
            )
            if metadata:
                import onnx

                m = onnx.load(str(tmp))
                for k, v in metadata.items():
                    m.metadata_props.add(key=k, value=v)
                onnx.save(m, str(tmp))
    except OSError as e:
        raise LearningError(f"{target}: cannot write ONNX file: {e.strerror or e}") from None
    except Exception as e:
        raise LearningError(f"ONNX export failed: {first_line(e)}") from None
    return target


def export_onnx(checkpoint: Path | str, path: Path | str) -> Path:
    """Checkpoint (file or training folder) -> ONNX file with the normaliser bounds in its metadata."""
    ck = load_checkpoint(checkpoint)
    meta = {
        "schema": SCHEMA,
        "schema_version": str(SCHEMA_VERSION),
        "x_norm": json.dumps(ck.x_norm.to_dict()),
        "y_norm": json.dumps(ck.y_norm.to_dict()),
        "network_period_s": str(ck.data_cfg.network_period),
        "data_fingerprint": ck.fingerprint,
    }
    return export_onnx_model(ck.model, path, meta)
