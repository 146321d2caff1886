"""onnxruntime sessions as the service runs them, for every caller that runs a bundle's graphs
(the service, the benchmarks, the run's runtime figures), so their timings are the service's.

Options: ``intra_op_num_threads`` = the caller's count (the service: physical cores // workers - 1, at least 1),
because the default pins one thread per physical core of the host and several workers would
oversubscribe; ``inter_op_num_threads`` = 1 and ``ORT_SEQUENTIAL`` (the graphs are chains, parallel
mode only adds threads); ``ORT_ENABLE_ALL`` graph optimisations; thread spinning off, so idle pools
do not burn the cores other workers and requests need; ``CPUExecutionProvider`` named explicitly.
onnxruntime is imported when a session is made (the core does not depend on it).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import onnxruntime as ort

PROVIDERS = ["CPUExecutionProvider"]


def session_options(threads: int) -> ort.SessionOptions:
    """The CPU session options above, with `threads` intra-op threads."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.add_session_config_entry("session.inter_op.allow_spinning", "0")
    return options


def cpu_session(path: str | Path, threads: int) -> ort.InferenceSession:
    """An onnxruntime session of the ONNX file `path` with ``session_options(threads)``."""
    import onnxruntime as ort

    return ort.InferenceSession(str(path), sess_options=session_options(threads), providers=PROVIDERS)
