"""The test matrix, defined once: dtypes (and devices, where present)."""

import pytest
import torch

DTYPES = [torch.float32, torch.float64]
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.fixture(params=DTYPES, ids=lambda d: str(d).removeprefix("torch."))
def dtype(request):
    return request.param


@pytest.fixture(params=DEVICES)
def device(request):
    return torch.device(request.param)


def tol(dtype):
    """(rtol, atol) suited to a dtype."""
    return (1e-5, 1e-6) if dtype == torch.float32 else (1e-10, 1e-12)
