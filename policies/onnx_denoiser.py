"""The diffusion denoiser on ONNX Runtime: exported from the loaded torch module, never shipped.

A DDIM chunk runs the U-Net once per step (10 for every bundled method), each a chain of ~150 small
convolutions, norms and activations on a (1, 8, 9) chunk: on a CPU its cost is per-operator overhead and
weight traffic, where ONNX Runtime's fused kernels are about twice as fast as a frozen TorchScript graph
(measured in ``studyapp bench policy``). The checkpoints stay torch files: the graph is exported from the
module as loaded (torch's TorchScript exporter, opset 17), kept in a cache folder keyed by the weights'
hash so a later process loads it in ~0.1 s instead of exporting again (~2 s), and used only after it agreed
with the eager module (:meth:`policies.diffusion.DiffusionPolicyModel.freeze_for_inference` checks it).
Nothing is downloaded.
"""

from __future__ import annotations

import hashlib
import io
import os
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path

import torch

OPSET = 17


def cache_dir() -> Path | None:
    """Where exported graphs are kept: ``$STUDYAPP_ONNX_CACHE`` ("" switches the cache off), else the
    user's cache folder."""
    env = os.environ.get("STUDYAPP_ONNX_CACHE")
    if env is not None:
        return Path(env) if env else None
    import platformdirs

    return Path(platformdirs.user_cache_dir("studyapp")) / "onnx"


def _key(module: torch.nn.Module, inputs: tuple[torch.Tensor, ...]) -> str:
    h = hashlib.sha256()
    h.update(f"{torch.__version__} opset{OPSET} {type(module).__qualname__}".encode())
    for x in inputs:
        h.update(f"{tuple(x.shape)} {x.dtype}".encode())
    for name, value in module.state_dict().items():
        h.update(name.encode())
        h.update(value.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:32]


def _export(module: torch.nn.Module, inputs: tuple[torch.Tensor, ...]) -> bytes:
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module, inputs, buf, input_names=["x", "k", "cond"], output_names=["out"],
            opset_version=OPSET, dynamo=False,
        )  # fmt: skip
    return buf.getvalue()


def _graph(module: torch.nn.Module, inputs: tuple[torch.Tensor, ...]) -> bytes:
    """The exported graph, from the cache when it holds these weights, else exported (and cached)."""
    folder = cache_dir()
    path = None if folder is None else folder / f"{_key(module, inputs)}.onnx"
    if path is not None and path.is_file():
        return path.read_bytes()
    graph = _export(module, inputs)
    if path is not None:
        try:  # atomically, so that two processes loading the same checkpoint never read half a file
            path.parent.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile(dir=path.parent, suffix=".tmp", delete=False) as f:
                f.write(graph)
            os.replace(f.name, path)
        except OSError:
            pass  # a read-only home: export again next time
    return graph


class OnnxDenoiser:
    """``net(x, k, cond)`` like the U-Net's forward, on an ONNX Runtime CPU session: x (B, T_p, D_a) float32,
    k (B,) int64, cond (B, D_c) float32 -> (B, T_p, D_a) float32 tensor. For the batch size it was made for."""

    def __init__(self, graph: bytes, threads: int) -> None:
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = max(1, int(threads))
        options.inter_op_num_threads = 1
        # no busy-waiting worker threads: on a 2-core machine they would take the control loop's core
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self._session = ort.InferenceSession(graph, options, providers=["CPUExecutionProvider"])

    def __call__(self, x: torch.Tensor, k: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        feed = {"x": x.numpy(), "k": k.numpy(), "cond": cond.numpy()}
        return torch.from_numpy(self._session.run(None, feed)[0])


def onnx_denoiser(
    module: torch.nn.Module, inputs: tuple[torch.Tensor, ...], threads: int | None = None
) -> Callable[..., torch.Tensor] | None:
    """An :class:`OnnxDenoiser` of ``module`` (on the CPU) for ``inputs``' shapes, or None where ONNX Runtime
    or the exporter is not installed or the export fails (the caller then keeps its torch path).

    One intra-op thread unless ``threads`` says otherwise, whatever torch's own setting: the graph's ~150
    small operators each wake the pool, and on this 2-core machine one thread denoised a chunk faster than
    two (22.5 against 31 ms, torch at 2 threads beside it, load 1.2), leaving the other core to the loop."""
    try:
        import onnxruntime  # noqa: F401  (the exporter's onnx is imported only when a graph is exported)
    except ImportError:
        return None
    try:
        graph = _graph(module, inputs)
        return OnnxDenoiser(graph, 1 if threads is None else threads)
    except Exception as exc:  # an exporter or runtime that cannot take this graph: stay on torch
        warnings.warn(f"ONNX Runtime denoiser unavailable ({type(exc).__name__}: {exc})", stacklevel=2)
        return None
