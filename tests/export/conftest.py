"""Export tests run torch with one thread.

On two shared cores, OpenMP's spinning makes torch's small forward passes (the parity references)
some fifty times slower with two threads than with one; the figures do not depend on it.
"""

import importlib.util

import pytest


@pytest.fixture(autouse=True)
def one_torch_thread():
    if importlib.util.find_spec("torch") is None:
        yield
        return
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
