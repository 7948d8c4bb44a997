import pytest


@pytest.fixture(autouse=True)
def _single_torch_thread(one_torch_thread):
    """The flow tests work on small tensors: one intra-op thread is faster than contended threads."""
    yield
