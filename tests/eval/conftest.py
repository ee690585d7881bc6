import pytest
import torch


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    # Tiny networks and images gain nothing from intra-op threads, and on a shared, busy CPU the
    # threads of one op wait for each other.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
