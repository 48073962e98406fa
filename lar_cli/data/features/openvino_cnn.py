"""The OpenVINO runtime: a torchvision backbone, already loaded and folded by
:class:`~lar_cli.data.features.torch_cnn.TorchExtractor`, converted and compiled for the CPU.

On CPUs OpenVINO runs the same network several times faster than eager torch (it plans the
whole graph, fuses the input normalisation and uses the AMX / AVX-512 units better). It is
compiled once per job with the throughput hint, and batches run as asynchronous requests, so
its streams stay busy while the caller collects the previous panorama's features.

OpenVINO is an optional extra: :func:`openvino_module` imports it where it is installed (None
elsewhere); importing this module does not.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import itertools
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from lar_cli.core.errors import one_line
from lar_cli.data.features.base import PRECISIONS, BatchedExtractor
from lar_cli.data.features.torch_cnn import TorchExtractor

OPENVINO_INSTALL = "pip install 'lar[openvino]'"
EXAMPLE_SHAPE = (2, 64, 64, 3)  # what conversion traces with; batch and view size stay dynamic


def openvino_module() -> Any | None:
    """The ``openvino`` package, or None where it is not installed (it is an optional extra)."""
    try:
        return importlib.import_module("openvino")
    except ImportError:
        return None


class ConversionFailed(Exception):
    """OpenVINO cannot convert or compile this network; the message is its reason, in one line."""


def openvino_precision(precision: str, core: Any) -> str:
    """OpenVINO's inference precision: ``auto`` is bf16 where the CPU runs it natively (AMX,
    AVX512-BF16: OpenVINO lists BF16 among its capabilities there), f32 elsewhere."""
    if precision == "auto":
        return "bf16" if "BF16" in core.get_property("CPU", "OPTIMIZATION_CAPABILITIES") else "f32"
    return {"bf16": "bf16", "fp32": "f32"}[precision]


def convert(model: Any) -> Any:
    """The torch module as an OpenVINO model taking RGB uint8 views of any batch and size.

    Tracing warns about deprecated TorchScript APIs on every call: noise for a user, hidden.
    """
    import torch

    ov = openvino_module()
    example = torch.zeros(EXAMPLE_SHAPE, dtype=torch.uint8)
    try:
        with warnings.catch_warnings(), torch.inference_mode(False):
            warnings.simplefilter("ignore")
            return ov.convert_model(model, example_input=example, input=[(-1, -1, -1, 3)])
    except Exception as exc:  # noqa: BLE001 - tracing and every frontend failure mean one thing
        raise ConversionFailed(one_line(exc, first=True, limit=160)) from None


class OpenVinoExtractor(BatchedExtractor):
    """A :class:`TorchExtractor`'s network run by OpenVINO on the CPU.

    The same weights, folded BatchNorm and normalisation, so features are interchangeable with
    torch's (cosine > 0.999; tests/test_openvino_runtime.py checks it). ``cache_dir`` holds the
    compiled network (OpenVINO's CACHE_DIR): a resumed job loads it instead of compiling.
    """

    in_worker = False
    runtime = "openvino"

    def __init__(self, source: TorchExtractor, precision: str = "auto", cache_dir: Path | None = None):
        if precision not in PRECISIONS:
            raise ValueError(f"unknown precision '{precision}'")
        ov = openvino_module()
        self.name, self.dim = source.name, source.dim
        self.weights_sha256, self.weights_label = source.weights_sha256, source.weights_label
        core = ov.Core()
        config = {
            "PERFORMANCE_HINT": "THROUGHPUT",
            "INFERENCE_PRECISION_HINT": openvino_precision(precision, core),
        }
        if cache_dir is not None:
            config["CACHE_DIR"] = str(cache_dir)
        model = convert(source.model)
        try:
            compiled = core.compile_model(model, "CPU", config)
        except Exception as exc:  # noqa: BLE001 - a plugin failure is reported, not a traceback
            raise ConversionFailed(one_line(exc, first=True, limit=160)) from None
        self.precision = compiled.get_property("INFERENCE_PRECISION_HINT").to_string()  # "bf16", "f32"
        self.runtime_label = f"openvino {importlib.metadata.version('openvino')} ({self.precision}, cpu)"
        count = int(compiled.get_property("OPTIMAL_NUMBER_OF_INFER_REQUESTS"))
        self._requests = [compiled.create_infer_request() for _ in range(max(1, count))]
        self._turn = itertools.cycle(range(len(self._requests)))
        self._in_flight: dict[int, tuple[int, int]] = {}  # request -> (ticket, batch) it computes
        self._outputs: dict[tuple[int, int], np.ndarray] = {}
        self._tickets = itertools.count()

    def __call__(self, views: np.ndarray) -> np.ndarray:
        return self.submit(views, len(views))()

    def _finish(self, request: int) -> None:
        """Wait for ``request`` (if it runs) and keep its output under its batch's key."""
        key = self._in_flight.pop(request, None)
        if key is not None:
            self._requests[request].wait()
            self._outputs[key] = self._requests[request].get_output_tensor(0).data.copy()

    def submit(self, views: np.ndarray, batch_size: int) -> Callable[[], np.ndarray]:
        """Start the batches of ``views`` on the requests in turn (a busy one is finished
        first, its output kept); the returned function waits for them and hands the features
        over in order. Requests run in order of submission, so taking them in turn rarely waits
        on a busy one while another is free."""
        ticket = next(self._tickets)
        batches = []
        for i, start in enumerate(range(0, len(views), batch_size)):
            request = next(self._turn)
            self._finish(request)
            self._requests[request].start_async(np.ascontiguousarray(views[start : start + batch_size]))
            self._in_flight[request] = (ticket, i)
            batches.append(((ticket, i), request))

        def collect() -> np.ndarray:
            for key, request in batches:
                if key not in self._outputs:  # then that request still computes this batch
                    self._finish(request)
            return np.concatenate([self._outputs.pop(key) for key, _ in batches]).astype(np.float32)

        return collect
