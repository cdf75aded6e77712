import os

import pytest
import torch

# Two cores on CI, two test processes (the Makefile's PYTEST_WORKERS): one thread each.
torch.set_num_threads(int(os.environ.get("NFWM_TEST_THREADS", "1")))


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(1234)
